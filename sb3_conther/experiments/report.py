"""
Study reports from the committed CSVs alone: per-run metrics, tables with 95 % bootstrap intervals over
seeds, factorial effects and contrasts, figures, and the blocks they fill in Markdown files.

A run's metric is the paper's: the share of validation transitions that succeed, averaged over the last
epochs. The intervals are percentile bootstraps over seeds (scipy), resampled within each set of runs.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import warnings
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_conther.experiments import runs as runner
from sb3_conther.experiments.runs import VARIANTS, label

if TYPE_CHECKING:
    from sb3_conther.experiments.study import Study

#: Runs by seed, each its CSV's columns.
Runs = dict[int, dict[str, np.ndarray]]
#: Pairs whose difference in the paper's metric each group's table reports when both ran: (ours, baseline).
PAIRS = (("conther_v1", "td3_her"), ("conther_v1", "sb3_td3_her"), ("tqc_context", "sb3_tqc_her"))
#: The paper's baselines, against whose mean and best CONTHER-v1's gain is reported (section IV-B).
PAPER_BASELINES = ("conther_v0", "td3_context", "td3_her", "td3")
DOCS_BEGIN, DOCS_END = "<!-- study {name}: begin (python -m sb3_conther.study report) -->", "<!-- study {name}: end -->"
#: The README's results table: ``report studies/<name>.yml --readme README.md`` rewrites what is between.
README_BEGIN = "<!-- table {name}: begin (python -m sb3_conther.study report studies/{name}.yml --readme README.md) -->"
README_END = "<!-- table {name}: end -->"
#: The studies' figure: success against env steps.
SUCCESS_PANELS = (("success_rate", "success rate (validation transitions)"), ("final_success_rate", "final-step success"))
#: The paper's panels (its Fig. 4), against epochs: what ``compare`` draws.
PAPER_PANELS = (
    ("actor_loss", "actor loss"),
    ("critic_loss", "critic loss"),
    ("mean_reward", "mean reward"),
    ("success_rate", "success rate (validation transitions)"),
)


def bootstrap_interval(samples: Sequence[np.ndarray], statistic: Any, n_resamples: int = 10_000) -> tuple[float, float]:
    """The 95 % percentile-bootstrap interval of ``statistic``, seeds resampled within each sample; NaN if one has < 2."""
    from scipy.stats import bootstrap

    if any(len(sample) < 2 for sample in samples):
        return math.nan, math.nan
    if all(np.ptp(sample) == 0 for sample in samples):  # every resample gives the same value
        value = float(statistic(*samples, axis=-1))
        return value, value
    data = tuple(np.asarray(sample, dtype=float) for sample in samples)
    result = bootstrap(
        data, statistic, n_resamples=n_resamples, method="percentile", vectorized=True, rng=np.random.default_rng(0)
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def _effect(samples: Sequence[np.ndarray], statistic: Any) -> tuple[float, float, float]:
    """``statistic`` of the samples and its :func:`bootstrap_interval`: what :func:`_fmt` writes."""
    return float(statistic(*samples)), *bootstrap_interval(samples, statistic)


def _mean_interval(sample: np.ndarray, digits: int = 3) -> str:
    return _fmt(*_effect([sample], _mean), digits)


# The statistics (in percentage points but the mean), vectorized over resamples as scipy's bootstrap calls them.
def _mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def _diff(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    return 100 * (np.mean(a, axis=axis) - np.mean(b, axis=axis))


def _over_mean(first: np.ndarray, *rest: np.ndarray, axis: int = -1) -> np.ndarray:
    return 100 * (np.mean(first, axis=axis) - np.mean([np.mean(r, axis=axis) for r in rest], axis=0))


def _weighted(*samples: np.ndarray, weights: np.ndarray, axis: int = -1) -> np.ndarray:
    """The samples' means weighted by ``weights`` and summed: an effect over the cells of a design."""
    return 100 * np.tensordot(weights, np.stack([np.mean(s, axis=axis) for s in samples]), axes=(0, 0))


def run_metrics(values: dict[str, np.ndarray], last: int = 5, threshold: float = 0.9) -> dict[str, float]:
    """
    A run's paper's metric and its final-step success, each the mean over the last ``last`` epochs, and the
    first epoch whose final-step success reaches ``threshold`` (NaN if none did).
    """
    reached = np.flatnonzero(values["final_success_rate"] >= threshold)
    return {
        "success": float(np.mean(values["success_rate"][-last:])),
        "final": float(np.mean(values["final_success_rate"][-last:])),
        "epochs_to": float(values["epoch"][reached[0]]) if reached.size else math.nan,
    }


def _metrics(runs: Runs, last: int) -> dict[str, np.ndarray]:
    """Each of :func:`run_metrics` over the runs, an array in the order of their seeds."""
    metrics = [run_metrics(runs[seed], last) for seed in sorted(runs)]
    return {key: np.array([m[key] for m in metrics]) for key in ("success", "final", "epochs_to")}


def read_results(
    folder: Path,
    epochs: int,
    variants: Sequence[str] | None = None,
    stop_when_solved: int | None = None,
    seeds: Sequence[int] | None = None,
    solved_success: float = 1.0,
) -> tuple[dict[str, Runs], list[str]]:
    """
    Finished runs per variant and seed from ``<folder>/<variant>/seed_<s>.csv`` (of ``variants`` and ``seeds``), and the rest.

    A run is finished with all its epochs (cut to ``epochs``), or stopped solved under ``stop_when_solved`` and
    ``solved_success``.
    """
    finished: dict[str, Runs] = {}
    partial = []
    for path in sorted(folder.glob("*/seed_*.csv")):
        values = runner.read_epochs(path)
        variant, seed = path.parent.name, int(path.stem.removeprefix("seed_"))
        if (variants is not None and variant not in variants) or (seeds is not None and seed not in seeds):
            continue
        if values and runner.complete(values, epochs, stop_when_solved, solved_success):
            finished.setdefault(variant, {})[seed] = {key: value[:epochs] for key, value in values.items()}
        else:
            partial.append(f"{variant}/seed_{seed} ({len(values.get('epoch', []))} of {epochs} epochs)")
    return finished, partial


def _fmt(mean: float, low: float, high: float, digits: int = 3, sign: bool = False) -> str:
    if math.isnan(mean):
        return "n/a"
    number = f"{mean:{'+' if sign else ''}.{digits}f}"
    return number if math.isnan(low) else f"{number} [{low:.{digits}f}, {high:.{digits}f}]"


def ordered_variants(variants: Sequence[str]) -> list[str]:
    known = list(VARIANTS)
    return sorted(variants, key=lambda v: (known.index(v) if v in known else len(known), v))


def variant_curves(finished: dict[str, Runs]) -> dict[str, list[dict[str, np.ndarray]]]:
    """:func:`plot_curves`' lines of :func:`read_results`' runs: per variant label, its runs in the order of their seeds."""
    return {label(v): [finished[v][seed] for seed in sorted(finished[v])] for v in ordered_variants(list(finished))}


def _groups(study: Study) -> dict[str, tuple[str, int]]:
    """Each group's task and epochs (those of its first runs), in the study's order."""
    groups: dict[str, tuple[str, int]] = {}
    for cell in study.cells():
        groups.setdefault(cell.group, (cell.task, cell.epochs))
    return groups


def group_table(study: Study, group: str, task: str, epochs: int, last: int = 5) -> tuple[str, dict[str, Any]]:
    """The Markdown table of one group, from its CSVs alone, and the numbers behind it."""
    finished, partial = study.group_runs_of(group, epochs)
    name = f"**{task}**" if group == task else f"**{group}** ({task})"
    lines = [
        f"{name}: {epochs} epochs of {study.episodes_per_epoch} episodes, "
        f"{study.eval_episodes} validation episodes per epoch; means over the last {last} epochs",
        "",
        "| variant | seeds | success rate (paper's metric) | final-step success "
        "| first epoch with final-step success >= 0.9 |",
        "|---|---|---|---|---|",
    ]
    numbers: dict[str, Any] = {}
    success: dict[str, np.ndarray] = {}  # per variant, over its seeds
    for variant in ordered_variants(list(finished)):
        runs = finished[variant]
        arrays = _metrics(runs, last)
        success[variant] = arrays["success"]
        cells = [_mean_interval(arrays[key]) for key in ("success", "final")]
        numbers.update({f"{variant}/{key}": float(np.mean(arrays[key])) for key in ("success", "final")})
        # A run that never reached 0.9 counts as epochs + 1 (censored), so the mean is a lower bound there.
        to = np.where(np.isnan(arrays["epochs_to"]), epochs + 1, arrays["epochs_to"])
        reached = int(np.sum(~np.isnan(arrays["epochs_to"])))
        if reached:
            cells.append(f"{_mean_interval(to, 1)} ({reached}/{len(to)} reached)")
        else:
            cells.append(f"not by epoch {epochs} (0/{len(to)})")
        seeds = ", ".join(str(seed) for seed in sorted(runs))
        lines.append(f"| {label(variant)} | {len(runs)} ({seeds}) | " + " | ".join(cells) + " |")
    gains = []
    # The paper's two headline numbers are for point reaching on its UR3 (our UR3Reach-v0, any servo);
    # on other tasks, and under other settings (a delay, a radius), the gains are shown without them.
    settings = {key for cell in study.cells() if cell.group == group for key, _ in cell.env_kwargs}
    on_paper_task = task.startswith("UR3Reach") and settings <= {"max_joint_acceleration"}
    baselines = [b for b in PAPER_BASELINES if b in success]
    if "conther_v1" in success and len(baselines) > 1:
        gain, low, high = _effect([success["conther_v1"], *(success[b] for b in baselines)], _over_mean)
        numbers["gain_over_mean_pp"] = gain
        paper = " (paper: +38.46)" if on_paper_task else ""
        names = ", ".join(label(b) for b in baselines)
        gains.append(f"- CONTHER-v1 over the mean of {names}: {_fmt(gain, low, high, 1, True)} pp{paper}")
    for ours, other in PAIRS:
        if ours in success and other in success:
            gain, low, high = _effect([success[ours], success[other]], _diff)
            numbers[f"gain_over_{other}_pp" if ours == "conther_v1" else f"gain_{ours}_over_{other}_pp"] = gain
            paper = " (paper: +28.21)" if (ours, other) == ("conther_v1", "td3_her") and on_paper_task else ""
            gains.append(f"- {label(ours)} over {label(other)}: {_fmt(gain, low, high, 1, True)} pp{paper}")
    if not success:  # nothing finished: the caption alone, no table without rows
        lines = lines[:1]
    if gains:
        title = "Gain in success rate (paper's metric), percentage points [95 % bootstrap interval over seeds]:"
        lines += ["", title, "", *gains]
    if partial:
        lines += ["", f"Not in the table (unfinished): {', '.join(partial)}."]
    missing = [f"{c.variant}/seed_{c.seed}" for c in study.cells() if c.group == group and not study.results_csv(c).is_file()]
    if missing:
        lines += ["", f"No results yet (queued or running): {', '.join(missing)}."]
    return "\n".join(lines), numbers


def plot_curves(
    study: Study,
    curves: dict[str, list[dict[str, np.ndarray]]],
    title: str,
    path: Path,
    bands: bool = True,
    panels: Sequence[tuple[str, str]] = SUCCESS_PANELS,
    x: str = "timesteps",
) -> Path | None:
    """
    Panels of CSV columns against env steps (or epochs): per line, the mean over its runs.

    :param curves: label -> the runs (each a CSV's columns) of one line; a run that stopped solved is
        shorter, and counts where it has epochs.
    :param bands: Also shade the 95 % bootstrap band over runs.
    :param x: ``timesteps`` (env steps at each epoch's end, as in the CSV) or ``epoch``.
    :return: ``path``, or None when there is nothing to draw.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curves:
        return None
    width = max(10, 4.2 * len(panels)) if len(curves) <= 6 else max(12, 4.6 * len(panels))
    fig, axes = plt.subplots(1, len(panels), figsize=(width, 3.6 if len(curves) <= 6 else 4.2), squeeze=False)
    # Once per line, not per panel: the runs padded to the longest, and that run's x values.
    lines = {name: (runner.padded(runs), max(runs, key=lambda run: len(run["epoch"]))) for name, runs in curves.items()}
    for ax, (key, panel) in zip(axes[0], panels, strict=True):
        for index, (name, (runs, longest)) in enumerate(lines.items()):
            values = np.stack([run[key] for run in runs])
            style = "-" if index < 10 else "--"  # matplotlib's cycle has 10 colours
            with warnings.catch_warnings():  # an epoch no run has (the losses before the first update)
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(values, axis=0)
            (line,) = ax.plot(longest[x], mean, style, label=f"{name} ({runner.seeds_label(len(runs))})")
            if bands and len(runs) > 1:
                columns = [column[~np.isnan(column)] for column in values.T]
                band = np.array([bootstrap_interval([c], _mean, n_resamples=2000) for c in columns])
                ax.fill_between(longest[x], band[:, 0], band[:, 1], color=line.get_color(), alpha=0.2)
        ax.set_title(panel)
        ax.set_xlabel(f"env steps (an epoch is {study.episodes_per_epoch} episodes)" if x == "timesteps" else "epoch")
        if "success" in key:
            ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8 if len(curves) <= 6 else 7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_group(study: Study, group: str, task: str, epochs: int, out: Path) -> Path | None:
    """A group's variants: mean and 95 % bootstrap band over seeds."""
    curves = variant_curves(study.group_runs_of(group, epochs)[0])
    return plot_curves(study, curves, f"{study.name}, {group}: mean over seeds, 95 % bootstrap band", out / f"{group}.png")


def _variant_runs(study: Study, group: str, variant: str | None = None) -> Runs:
    """The finished runs of ``variant`` in ``group`` (default: its only one, as in a factorial cell), by seed."""
    variant = variant or study.group_variants(group)[0]
    return study.group_runs_of(group, variants=[variant])[0].get(variant, {})


def _cells(study: Study) -> Iterator[tuple[str, dict[str, str], Runs]]:
    """Per group of a factorial study: its name, its levels and its finished runs."""
    for group in study.groups:
        name = str(group.get("name", group["task"]))
        yield name, {k: str(v) for k, v in group["levels"].items()}, _variant_runs(study, name)


def _cell_runs(study: Study, last: int) -> dict[str, tuple[dict[str, str], dict[str, np.ndarray], list[int]]]:
    """Per group of a factorial study: its levels, its finished runs' metrics (arrays over seeds) and their seeds."""
    return {name: (levels, _metrics(runs, last), sorted(runs)) for name, levels, runs in _cells(study)}


def _design(study: Study, cells: dict[str, Any]) -> list[str] | None:
    """The groups of the full 2^k design in the order of its corners (first factor slowest), or None if one is missing."""
    by_levels = {tuple(levels[f] for f in study.factors): name for name, (levels, _, _) in cells.items()}
    corners = list(itertools.product(*study.factors.values()))
    if not all(corner in by_levels for corner in corners):
        return None
    return [by_levels[corner] for corner in corners]


def factorial_report(study: Study, last: int = 5) -> str:
    """
    A factorial study's report: every cell, each factor's main effect, the two-factor interactions and the
    declared contrasts, each with its 95 % bootstrap interval over seeds (resampled within each cell).

    The effects use the cells of the full design. A main effect is the mean over the cells at a factor's
    second level minus that at its first; an interaction of two factors is how much the first's effect
    changes when the second goes from its first level to its second.
    """
    factors = study.factors
    names = list(factors)
    if any(len(levels) != 2 for levels in factors.values()):
        raise ValueError(f"study {study.name}: the factorial report takes two levels per factor, got {factors}")
    cells = _cell_runs(study, last)
    lines = [
        f"**{study.name}**: every cell of the design and the other arms, {study.eval_episodes} validation episodes per "
        f"epoch; means over the last {last} epochs [95 % bootstrap interval over seeds]",
        "",
        "| cell | " + " | ".join(names) + " | seeds | success rate (paper's metric) | final-step success |",
        "|---|" + "---|" * len(names) + "---|---|---|",
    ]
    for name, (levels, arrays, seeds) in cells.items():
        if seeds:
            row = [f"{len(seeds)} ({', '.join(map(str, seeds))})", *(_mean_interval(arrays[k]) for k in ("success", "final"))]
        else:
            row = ["no finished run yet", "", ""]
        lines.append(f"| {name} | " + " | ".join(levels[f] for f in names) + " | " + " | ".join(row) + " |")
    design = _design(study, cells)
    samples = [cells[name][1]["success"] for name in design] if design else []
    if not design or any(len(sample) < 2 for sample in samples):
        lines += ["", "Effects: not yet (every cell of the full design needs at least two finished seeds)."]
    else:
        k = len(names)
        # Corner i's level of each factor, -1 (first) or +1 (second), as itertools.product orders the corners.
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=k)))
        lines += [
            "",
            f"Main effects, percentage points of success rate (second level minus first, over the {2**k} cells):",
            "",
        ]
        for f, name in enumerate(names):
            effect = _effect(samples, functools.partial(_weighted, weights=signs[:, f] / 2 ** (k - 1)))
            lines.append(f"- {name} ({factors[name][0]} -> {factors[name][1]}): {_fmt(*effect, 1, True)}")
        lines += ["", "Two-factor interactions (the change in the first factor's effect when the second changes), pp:", ""]
        for f, g in itertools.combinations(range(k), 2):
            value, low, high = _effect(samples, functools.partial(_weighted, weights=signs[:, f] * signs[:, g] / 2 ** (k - 2)))
            clear = " (its interval excludes 0)" if low > 0 or high < 0 else ""
            lines.append(f"- {names[f]} x {names[g]}: {_fmt(value, low, high, 1, True)}{clear}")
    if study.contrasts or study.weighted_contrasts:
        lines += ["", contrasts_section(study, last)]
    return "\n".join(lines)


def contrasts_section(study: Study, last: int = 5) -> str:
    """The declared contrasts: ours minus the baseline in the paper's metric, with the bootstrap interval over seeds."""
    lines = ["Contrasts, percentage points of success rate [95 % bootstrap interval over seeds]:", ""]

    def success(item: str) -> np.ndarray:
        return _metrics(_variant_runs(study, *study.contrast_runs(item)), last)["success"]

    for ours, other in study.contrasts:
        a, b = success(ours), success(other)
        text = _fmt(*_effect([a, b], _diff), 1, True) if len(a) and len(b) else "not yet"
        lines.append(f"- {ours} minus {other}: {text}")
    for name, weights in study.weighted_contrasts:
        samples = [success(item) for item in weights]
        terms = " ".join(
            f"{'+' if w >= 0 else '-'} {'' if abs(w) == 1 else f'{abs(w):g} '}{item}" for item, w in weights.items()
        ).removeprefix("+ ")
        statistic = functools.partial(_weighted, weights=np.array(list(weights.values())))
        text = _fmt(*_effect(samples, statistic), 1, True) if all(len(x) for x in samples) else "not yet"
        lines.append(f"- {name} ({terms}): {text}")
    return "\n".join(lines)


def plot_cells(study: Study, out: Path) -> Path | None:
    """Every group of a factorial study: the mean over its seeds (no bands: a dozen lines)."""
    curves = {name: [runs[seed] for seed in sorted(runs)] for name, _, runs in _cells(study) if runs}
    return plot_curves(study, curves, f"{study.name}: mean over seeds", out / "cells.png", bands=False)


#: The validation diagnostics the report shows beside success (CSV column, heading, digits); runs of 0.4.0 and
#: earlier have none of them.
DIAGNOSTIC_COLUMNS = (
    ("saturated_share", "saturated share (abs a > 0.95)", 3),
    ("mean_abs_action", "mean abs action", 3),
    ("overestimation", "overestimation Q(s0, mu(s0)) - return", 2),
    ("final_distance", "final distance (m)", 3),
)


def _arms(study: Study) -> dict[str, tuple[str, str]]:
    """Every set of runs the report compares: ``group`` (a factorial cell) or ``group/variant``, -> (group, variant)."""
    arms: dict[str, tuple[str, str]] = {}
    for cell in study.cells():
        name = cell.group if study.factors else f"{cell.group}/{cell.variant}"
        arms.setdefault(name, (cell.group, cell.variant))
    return arms


def diagnostics_table(study: Study, last: int = 5) -> str:
    """
    Per arm, the validation diagnostics (:data:`DIAGNOSTIC_COLUMNS`) beside success: the mean over its seeds of each
    run's mean over the last ``last`` epochs, with the 95 % bootstrap interval, over the runs that recorded them (the
    seeds column counts those). Empty when no run recorded them.
    """
    rows = []
    for name, (group, variant) in _arms(study).items():
        # Only the runs that recorded the diagnostics (an arm may hold older runs too): the seeds and success of those.
        runs = {seed: run for seed, run in _variant_runs(study, group, variant).items() if "saturated_share" in run}
        if not runs:
            continue
        success = _mean_interval(_metrics(runs, last)["success"])
        cells = []
        for column, _, digits in DIAGNOSTIC_COLUMNS:
            values = np.array([np.mean(run[column][-last:]) if column in run else math.nan for run in runs.values()])
            cells.append(_mean_interval(values[~np.isnan(values)], digits) if np.any(~np.isnan(values)) else "n/a")
        rows.append(f"| {name} | {len(runs)} | {success} | " + " | ".join(cells) + " |")
    if not rows:
        return ""
    heading = " | ".join(title for _, title, _ in DIAGNOSTIC_COLUMNS)
    return "\n".join(
        [
            f"Diagnostics of the deterministic validation actions, means over the last {last} epochs [95 % bootstrap "
            "interval over seeds]; the actions in the actor's [-1, 1] units; the overestimation is the first critic's "
            "value at each validation episode's start minus the discounted return that episode then got:",
            "",
            f"| arm | seeds | success rate (paper's metric) | {heading} |",
            "|---|---|---|" + "---|" * len(DIAGNOSTIC_COLUMNS),
            *rows,
        ]
    )


def _run_versions(path: Path) -> list[dict[str, str]]:
    """The library versions of every start whose epochs a run's results keep (its JSON's; none if it recorded none)."""
    info = json.loads(path.read_text())
    return [start.get("versions", {}) for start in [*info.get("earlier_starts", []), info] if start.get("versions")]


def versions_note(study: Study) -> str:
    """
    A line per library whose recorded version differs between the arms the report compares, naming which arm ran
    under which; empty when they agree. Runs that recorded no versions (before 0.4.0) are left out of the comparison.
    """
    seen: dict[str, dict[str, set[str]]] = {}  # library -> version -> arms
    for name, (group, variant) in _arms(study).items():
        for path in sorted((study.group_results(group) / variant).glob("seed_*.json")):
            for versions in _run_versions(path):
                for library, value in versions.items():
                    seen.setdefault(library, {}).setdefault(value, set()).add(name)
    lines = []
    for library, by_version in seen.items():
        arms_of = {version: arms for version, arms in by_version.items()}
        if len(arms_of) > 1 and any(arms != next(iter(arms_of.values())) for arms in arms_of.values()):
            parts = [f"{version} ({', '.join(sorted(arms))})" for version, arms in sorted(arms_of.items())]
            lines.append(f"- {library}: " + "; ".join(parts))
    if not lines:
        return ""
    return "\n".join(["The arms compared here ran under different library versions (from each run's JSON):", "", *lines])


def compute_table(study: Study) -> str:
    """Wall time and machine speed per finished run, from the ``.json`` files beside the CSVs."""
    lines = ["| run | wall time (min) | matmul GFLOP/s at its start |", "|---|---|---|"]
    mujoco: Counter[str] = Counter()
    for path in sorted(study.results.glob("*/*/seed_*.json")):
        info = json.loads(path.read_text())
        # A run resumed under another MuJoCo counts as both, in order ("4.1.0, then 4.2.0").
        starts = [*info.get("earlier_starts", []), info]
        mujocos = [start.get("versions", {}).get("mujoco", "not recorded") for start in starts]
        mujoco[", then ".join(name for name, _ in itertools.groupby(mujocos))] += 1
        key = f"{path.parent.parent.name}/{path.parent.name}/{path.stem}"
        wall = f"{info['wall_s'] / 60:.1f}"
        epochs, timed = info.get("epochs"), info.get("epochs_timed")
        if epochs and timed and timed < epochs:  # resumed: scaled to the whole run, and said so
            wall = f"{info['wall_s'] / 60 * epochs / timed:.1f} (from {timed} of {epochs} epochs, resumed)"
        elif epochs and timed == 0:  # every epoch trained by a start that died before it said how long it took
            wall = f"not timed (its {epochs} epochs ended under an earlier start)"
        lines.append(f"| {key} | {wall} | {info['matmul_gflops']:.0f} |")
    if len(lines) == 2:
        return ""
    if set(mujoco) != {"not recorded"}:  # runs of 0.4.0 and later record it; say it once it is known
        lines.append("\nMuJoCo of the runs: " + ", ".join(f"{name} ({count})" for name, count in sorted(mujoco.items())) + ".")
    return "\n".join(lines)


def report(study: Study, last: int = 5) -> str:
    """
    Every group's table and figure (a factorial study: its cells and effects), from the CSVs alone.

    Writes ``<results>/summary.md`` and returns its text.
    """
    study.results.mkdir(parents=True, exist_ok=True)
    parts = []
    if study.factors:  # its report has the contrasts
        parts.append(factorial_report(study, last))
        figure = plot_cells(study, study.results)
        if figure is not None:
            parts.append(f"![learning curves]({figure.name})")
    else:
        for group, (task, epochs) in _groups(study).items():
            table, _ = group_table(study, group, task, epochs, last)
            figure = plot_group(study, group, task, epochs, study.results)
            parts.append(table + (f"\n\n![{group}]({figure.name})" if figure else ""))
        if study.contrasts or study.weighted_contrasts:
            parts.append(contrasts_section(study, last))
    for extra in (diagnostics_table(study, last), versions_note(study)):
        if extra:
            parts.append(extra)
    compute = compute_table(study)
    if compute:
        parts.append("Compute per run (one torch thread each; machines differ about 3x, so the matmul speed):\n\n" + compute)
    text = "\n\n".join(parts) + "\n"
    (study.results / "summary.md").write_text(text)
    return text


def docs_block(study: Study, text: str, docs: Path) -> str:
    """``text`` as the block of ``study`` in a Markdown file under ``docs``' folder (figure links made relative)."""
    relative = os.path.relpath(study.results, docs.resolve().parent)
    linked = text.replace("](", f"]({relative}/").replace(f"]({relative}/http", "](http")
    return f"{DOCS_BEGIN.format(name=study.name)}\n{linked}{DOCS_END.format(name=study.name)}"


def update_docs(study: Study, text: str, docs: Path) -> None:
    """Replace (or append) the study's block in ``docs``."""
    _replace_block(docs, DOCS_BEGIN.format(name=study.name), DOCS_END.format(name=study.name), docs_block(study, text, docs))


def readme_table(study: Study, last: int = 5) -> str:
    """The table of the study's first group alone (its header and rows), as the README shows it."""
    group, (task, epochs) = next(iter(_groups(study).items()))
    table, _ = group_table(study, group, task, epochs, last)
    return "\n".join(line for line in table.splitlines() if line.startswith("|"))


def update_readme(study: Study, readme: Path) -> None:
    """Rewrite the study's table block in ``readme``, which must already hold its markers."""
    begin, end = README_BEGIN.format(name=study.name), README_END.format(name=study.name)
    if begin not in readme.read_text():
        raise SystemExit(f"{readme} has no line {begin!r}: put it, and {end!r} after it, where the table goes")
    _replace_block(readme, begin, end, f"{begin}\n{readme_table(study)}\n{end}")


def _replace_block(path: Path, begin: str, end: str, block: str) -> None:
    content = path.read_text() if path.is_file() else ""
    if begin in content and end in content:
        head, rest = content.split(begin, 1)
        content = head + block + rest.split(end, 1)[1]
    else:
        content = content.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(content)
