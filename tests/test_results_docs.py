"""
docs/results.md against the committed CSVs, in both directions: the generated blocks and the prose around them.

Blocks: every study block in docs/results.md is, line for line, what
``python -m sb3_conther.study report studies/<name>.yml --docs docs/results.md`` writes from the committed
CSVs and ``.json`` files (no line more, none missing, same order), and every study whose own results folder
holds CSVs has its block.

Prose, the rule: a *measured figure* is a decimal (0.586, 1.16x), a signed number (+4.0, -2.8, +25) or an
interval ([1.3, 6.7]; a value followed by its interval, 32.3 [27.5, 37.1], is one figure), anywhere in
docs/results.md outside the generated blocks, fenced code and inline code. Unsigned integers (epochs, seeds,
episode counts, minutes, GFLOP/s, "28 points") and version numbers (0.1.0) are exempt. Every measured
figure must be

1. written exactly as it stands in the generated block of a study its paragraph is about: the studies the
   paragraph (or list item, or table row) names as `name` or studies/name.yml, else those its section's
   heading names; or
2. inside one of the phrases of ``CLAIMS``, which this module recomputes from the CSVs (per seed, per epoch
   window, wall-time ratios, seed 0 of a study still running) and which must appear verbatim; or
3. inside one of the phrases of ``ALLOWED``, each saying why its figures are not from the CSVs (and, where
   one holds them, the committed file that does: checked).

Every claim and every allowed phrase must be found, so a figure changed inside one fails as well.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from unittest import mock

import numpy as np

from sb3_conther import study
from sb3_conther.experiments import report as reports

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs" / "results.md"
STUDIES = [path.stem for path in sorted((ROOT / "studies").glob("*.yml"))]

# ------------------------------------------------------------------------------------------------- blocks


@functools.cache
def load(name: str) -> study.Study:
    return study.Study.load(ROOT / "studies" / f"{name}.yml")


def has_csvs(name: str) -> bool:
    """Whether the study's own results folder holds a run's CSV (then docs/results.md must publish its block)."""
    return any(load(name).results.glob("*/*/seed_*.csv"))


@functools.cache
def regenerated(name: str) -> str:
    """
    The block `study report --docs` writes for study ``name``, markers included, from the committed files.

    ``report`` runs on a copy of the study's results (it writes a summary.md there) and draws no figure: a
    figure's link is written wherever ``plot_curves`` would have drawn one.
    """
    loaded = load(name)

    def no_drawing(_study: study.Study, curves: dict, _title: str, path: Path, bands: bool = True) -> Path | None:
        return path if curves else None

    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "results"
        if loaded.results.is_dir():
            shutil.copytree(loaded.results, copy, ignore=shutil.ignore_patterns("*.png", "summary.md"))
        with mock.patch.object(reports, "plot_curves", no_drawing):
            text = reports.report(dataclasses.replace(loaded, results=copy))
    return reports.docs_block(loaded, text, DOCS)


def restore(name: str) -> str:
    return f"`python -m sb3_conther.study report studies/{name}.yml --docs docs/results.md`"


BLOCK = re.compile(r"<!-- study (\S+): begin .*?<!-- study \1: end -->", re.S)


def block_problems(text: str) -> list[str]:
    """What is wrong with the study blocks of ``text`` (docs/results.md's content); empty when nothing is."""
    problems = []
    for name in sorted(set(re.findall(r"<!-- study (\S+): begin", text)) - set(STUDIES)):
        problems.append(f"docs/results.md has a block for study {name}, which no studies/*.yml declares: remove it")
    for name in STUDIES:
        begin, end = reports.DOCS_BEGIN.format(name=name), reports.DOCS_END.format(name=name)
        if begin not in text:
            # A study with no CSVs of its own yet may be absent (one whose groups so far only reuse another
            # study's runs, or that has not started).
            if has_csvs(name):
                problems.append(
                    f"docs/results.md has no block for study {name}, whose results hold CSVs: restore it with {restore(name)}"
                )
            continue
        if text.count(begin) > 1 or end not in text.split(begin, 1)[1]:
            problems.append(f"study {name}: its block must appear once, between {begin!r} and {end!r}")
            continue
        published = begin + text.split(begin, 1)[1].split(end, 1)[0] + end
        expected = regenerated(name)
        if published != expected:
            diff = difflib.unified_diff(
                published.splitlines(), expected.splitlines(), "published", "from the CSVs", n=0, lineterm=""
            )
            problems.append(
                f"study {name}: its block is not what the committed CSVs give (run {restore(name)}):\n" + "\n".join(diff)
            )
    return problems


# -------------------------------------------------------------------------------------------------- prose

_VALUE = r"(?:(?<![\w.])[+-])?(?<![\w.])\d+\.\d+(?!\.?\d)|(?<![\w.)\]])[+-]\d+(?!\d|\.\d)"
_INTERVAL = r"\[\s*[+-]?\d+\.\d+,\s*[+-]?\d+\.\d+\s*\]"
#: A measured figure: a decimal or a signed number, with the interval that follows it if any, or an interval.
FIGURE = re.compile(rf"(?:{_VALUE})(?:\s+{_INTERVAL})?|{_INTERVAL}")
BARE = re.compile(rf"{_VALUE}|{_INTERVAL}")


def _normal(figure: str) -> str:
    return re.sub(r"\s+", " ", figure).replace("[ ", "[").replace(" ]", "]")


@functools.cache
def generated_figures(name: str) -> frozenset[str]:
    """The figures of a study's generated block, each value and interval alone as well as together."""
    block = regenerated(name)
    return frozenset(_normal(f) for pattern in (FIGURE, BARE) for f in pattern.findall(block))


# The package's readers, per run, as the report computes them (last 5 epochs).


@functools.cache
def runs(name: str, group: str, variant: str) -> dict[int, dict[str, np.ndarray]]:
    loaded = load(name)
    finished, _ = reports.read_results(loaded.group_results(group), loaded.group_epochs(group), [variant])
    return finished.get(variant, {})


def success(name: str, group: str, variant: str, seed: int | None = None) -> float:
    """A run's paper's metric, or with no seed the mean over its finished seeds."""
    found = runs(name, group, variant)
    seeds = sorted(found) if seed is None else [seed]
    return float(np.mean([reports.run_metrics(found[s])["success"] for s in seeds]))


def window(name: str, group: str, variant: str, first: int, last: int) -> float:
    """Success rate over epochs ``first``-``last`` (1-based, inclusive), mean over seeds."""
    return float(np.mean([np.mean(run["success_rate"][first - 1 : last]) for run in runs(name, group, variant).values()]))


def wall(name: str, group: str, variant: str, seed: int) -> float:
    """A run's wall time in minutes, scaled to the whole run when it was resumed (as the compute table does)."""
    info = json.loads((load(name).results / group / variant / f"seed_{seed}.json").read_text())
    epochs, timed = info.get("epochs"), info.get("epochs_timed")
    return info["wall_s"] / 60 * (epochs / timed if epochs and timed and timed < epochs else 1)


def mean_wall(name: str, group: str, variant: str) -> float:
    return float(np.mean([wall(name, group, variant, seed) for seed in runs(name, group, variant)]))


def pp(value: float) -> str:
    """A difference of shares in signed percentage points, as the tables write it."""
    return f"{100 * value:+.1f}"


def per_seed(name: str, group: str, ours: str, other: str) -> list[str]:
    """Ours, then the other's success per seed (3 decimals), then ours minus the other's (pp), seed by seed."""
    seeds = sorted(set(runs(name, group, ours)) & set(runs(name, group, other)))
    a = [success(name, group, ours, s) for s in seeds]
    b = [success(name, group, other, s) for s in seeds]
    return [f"{x:.3f}" for x in a] + [f"{x:.3f}" for x in b] + [pp(x - y) for x, y in zip(a, b, strict=True)]


STUDY_PY = "sb3_conther/experiments/report.py"


def decomposition_seed0(cell: str, seed: int = 0) -> dict[str, float]:
    """A seed (0 unless given) of a decomposition cell (its CSV, or reach's for a reused corner): metrics, last actor loss."""
    (variant,) = load("decomposition").group_variants(cell)
    run = runs("decomposition", cell, variant)[seed]
    return {**reports.run_metrics(run), "actor_loss": float(run["actor_loss"][-1])}


def fetch_sb3_sentence() -> list[str]:
    """SB3's TD3+HER on FetchReach: seed 1 at epoch 8 and at its end, seeds 2 and 0, and how far 2 and 0 are behind."""
    sb3 = runs("fetch", "FetchReach-v4", "sb3_td3_her")
    them = min(success("fetch", "FetchReach-v4", v) for v in ("conther_v1", "td3_her"))

    def behind(seed: int) -> str:
        gap = 100 * (them - success("fetch", "FetchReach-v4", "sb3_td3_her", seed))
        return "half a point" if 0 <= gap <= 0.5 else "one" if 0 <= gap <= 1.0 else f"{gap:.1f} points"

    return [
        f"{sb3[1]['success_rate'][7]:.2f}",
        f"{sb3[1]['success_rate'][-1]:.2f}",
        f"{success('fetch', 'FetchReach-v4', 'sb3_td3_her', 2):.3f}",
        behind(2),
        f"{success('fetch', 'FetchReach-v4', 'sb3_td3_her', 0):.3f}",
        behind(0),
    ]


def fetch_final_from_epoch_2() -> str:
    """CONTHER-v1's and TD3+HER's lowest final-step success on FetchReach from the second epoch on."""
    lowest = min(
        float(run["final_success_rate"][1:].min())
        for v in ("conther_v1", "td3_her")
        for run in runs("fetch", "FetchReach-v4", v).values()
    )
    return "1.0" if lowest == 1.0 else f"{lowest:.3f}"


def best_final(name: str, group: str, variant: str) -> tuple[float, int]:
    """The best single epoch's final-step success over a variant's seeds, and its seed."""
    found = runs(name, group, variant)
    seed = max(found, key=lambda s: float(found[s]["final_success_rate"].max()))
    return float(found[seed]["final_success_rate"].max()), seed


def ratio(name: str, group: str, seed: int, ours: str = "conther_v1", other: str = "td3_her") -> float:
    return wall(name, group, ours, seed) / wall(name, group, other, seed)


def gain_without_sign(name: str, group: str, ours: str, other: str) -> str:
    """ours minus other, pp, with the bootstrap interval group_table gives it, written without the sign."""

    def diff(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
        return 100 * (np.mean(a, axis=axis) - np.mean(b, axis=axis))

    a = np.array([success(name, group, ours, seed) for seed in sorted(runs(name, group, ours))])
    b = np.array([success(name, group, other, seed) for seed in sorted(runs(name, group, other))])
    return reports._fmt(float(diff(a, b)), *reports.bootstrap_interval([a, b], diff), 1)


@dataclasses.dataclass(frozen=True)
class Claim:
    """A phrase of the prose whose figures are recomputed: ``template`` filled with ``values()``."""

    template: str
    values: Callable[[], list[str]]

    def phrase(self) -> str:
        return self.template.format(*self.values())


REACH, CIRCLE, SINUSOID, SPIRAL = "UR3Reach-v0", "UR3Circle-v0", "UR3Sinusoid-v0", "UR3Spiral-v0"
CLAIMS = [
    # relabel_fix (seed 0)
    Claim(
        "end within {} points of each other",
        lambda: [f"{abs(100 * (success('relabel_fix', REACH, 'conther_v1') - success('relabel_fix', REACH, 'td3_her'))):.1f}"],
    ),
    # reach (seeds 0-2)
    Claim(
        "ahead of its window of one by {6}, {7} and {8} points on seeds 0, 1 and 2",
        lambda: per_seed("reach", REACH, "conther_v1", "td3_her"),
    ),
    Claim(
        "the two without hindsight relabelling ({} and {}), not from the window",
        lambda: [f"{success('reach', REACH, v):.3f}" for v in ("td3_context", "td3")],
    ),
    Claim("ends {} points below CONTHER-v1", lambda: [gain_without_sign("reach", REACH, "conther_v1", "sb3_td3_her")]),
    Claim(
        "CONTHER's window of one is {} points above it too",
        lambda: [f"{100 * (success('reach', REACH, 'td3_her') - success('reach', REACH, 'sb3_td3_her')):.0f}"],
    ),
    Claim(
        "sits with TD3+HER, {} points below v1, on all three seeds {}",
        lambda: [
            f"{100 * (success('reach', REACH, 'conther_v1') - success('reach', REACH, 'conther_v0')):.1f}",
            ", ".join(dict.fromkeys(f"{success('reach', REACH, 'conther_v0', s):.2f}" for s in (0, 1, 2))),
        ],
    ),
    Claim(
        "CONTHER-v1 took {}x TD3+HER's wall time ({} against {} min, seed 2)",
        lambda: [
            f"{ratio('reach', REACH, 2):.2f}",
            f"{wall('reach', REACH, 'conther_v1', 2):.1f}",
            f"{wall('reach', REACH, 'td3_her', 2):.1f}",
        ],
    ),
    # decomposition: single seeds the block's means do not show
    Claim(
        "seed 0's actor loss ending at {} and {} by epoch 25",
        lambda: [f"{decomposition_seed0(f'transformer-td3-{t}')['actor_loss']:+.1f}" for t in ("delayed", "episode")],
    ),
    Claim(
        "seed 1 of the delayed corner reached {} where seeds 0 and 2 stay near zero",
        lambda: [f"{decomposition_seed0('transformer-td3-delayed', seed=1)['success']:.3f}"],
    ),
    # tqc
    Claim(
        "The context run took {}x the wall time ({} against {} min)",
        lambda: [
            f"{ratio('tqc', REACH, 0, 'tqc_context', 'sb3_tqc_her'):.1f}",
            f"{wall('tqc', REACH, 'tqc_context', 0):.1f}",
            f"{wall('tqc', REACH, 'sb3_tqc_her', 0):.1f}",
        ],
    ),
    Claim(
        "over 3 seeds, at {}x the wall time",
        lambda: [f"{mean_wall('tqc', 'FetchReach-v4', 'tqc_context') / mean_wall('tqc', 'FetchReach-v4', 'sb3_tqc_her'):.1f}"],
    ),
    # fetch
    Claim("both at final-step success {} from the first or second epoch", lambda: [fetch_final_from_epoch_2()]),
    Claim(
        "SB3's seed 1 collapsed at epoch 8 ({}) and ended at {}, while its seed 2 ({}) came within {} of them and its "
        "seed 0 ({}) within {};",
        fetch_sb3_sentence,
    ),
    # trajectory: UR3Circle-v0
    Claim(
        "CONTHER-v1 {}, {} and {}, TD3+HER {}, {} and {} ({}, {} and {} points)",
        lambda: per_seed("trajectory", CIRCLE, "conther_v1", "td3_her"),
    ),
    Claim(
        "(CONTHER-v1's best epoch: {}, seed {})",
        lambda: [
            f"{best_final('trajectory', CIRCLE, 'conther_v1')[0]:.2f}",
            str(best_final("trajectory", CIRCLE, "conther_v1")[1]),
        ],
    ),
    Claim(
        "CONTHER-v1 took {}x (seed 1) and {}x (seed 2) TD3+HER's wall time",
        lambda: [f"{ratio('trajectory', CIRCLE, s):.2f}" for s in (1, 2)],
    ),
    Claim(
        "at the starts: CONTHER-v1 {}x and {}x TD3+HER's wall time",
        lambda: [f"{ratio('trajectory', CIRCLE, s):.2f}" for s in (1, 2)],
    ),
    # trajectory: UR3Sinusoid-v0
    Claim(
        "CONTHER-v1 {}, {} and {}, TD3+HER {}, {} and {} ({}, {} and {} points)",
        lambda: per_seed("trajectory", SINUSOID, "conther_v1", "td3_her"),
    ),
    Claim(
        "(success rate over epochs 11-15, then 16-20: CONTHER-v1 {} to {}, TD3+HER {} to {})",
        lambda: [f"{window('trajectory', SINUSOID, v, a, a + 4):.3f}" for v in ("conther_v1", "td3_her") for a in (11, 16)],
    ),
    Claim(
        "(best single epoch {} and {})",
        lambda: [f"{best_final('trajectory', SINUSOID, v)[0]:.2f}" for v in ("conther_v1", "td3_her")],
    ),
    Claim(
        "and {}x the wall time ({} against {} min on average",
        lambda: [
            f"{mean_wall('trajectory', SINUSOID, 'conther_v1') / mean_wall('trajectory', SINUSOID, 'td3_her'):.2f}",
            f"{mean_wall('trajectory', SINUSOID, 'conther_v1'):.1f}",
            f"{mean_wall('trajectory', SINUSOID, 'td3_her'):.1f}",
        ],
    ),
    # trajectory: UR3Spiral-v0
    Claim(
        "CONTHER-v1 {} and {}, TD3+HER {} and {} ({} and {} points)",
        lambda: per_seed("trajectory", SPIRAL, "conther_v1", "td3_her"),
    ),
    Claim(
        "(success rate over epochs 11-15, then 16-20: {} to {} and {} to {})",
        lambda: [f"{window('trajectory', SPIRAL, v, a, a + 4):.3f}" for v in ("conther_v1", "td3_her") for a in (11, 16)],
    ),
    Claim(
        "CONTHER-v1 took {}x TD3+HER's wall time ({} against {} min); seed 0's two overlapped only in part "
        "({} against {} min)",
        lambda: [
            f"{ratio('trajectory', SPIRAL, 1):.2f}",
            *(f"{wall('trajectory', SPIRAL, v, s):.1f}" for s in (1, 0) for v in ("conther_v1", "td3_her")),
        ],
    ),
    # circle_long: UR3Circle-v0 for 60 epochs (seeds 0-1)
    Claim(
        "CONTHER-v1 {} and {}, TD3+HER {} and {} ({} and {} points)",
        lambda: per_seed("circle_long", CIRCLE, "conther_v1", "td3_her"),
    ),
    Claim(
        "success rate over epochs 16-20, 36-40 and 56-60: CONTHER-v1 {}, {} and {}, TD3+HER {}, {} and {}",
        lambda: [f"{window('circle_long', CIRCLE, v, a, a + 4):.3f}" for v in ("conther_v1", "td3_her") for a in (16, 36, 56)],
    ),
    Claim(
        "CONTHER-v1 took {}x TD3+HER's wall time ({} against {} min on average)",
        lambda: [
            f"{mean_wall('circle_long', CIRCLE, 'conther_v1') / mean_wall('circle_long', CIRCLE, 'td3_her'):.2f}",
            f"{mean_wall('circle_long', CIRCLE, 'conther_v1'):.1f}",
            f"{mean_wall('circle_long', CIRCLE, 'td3_her'):.1f}",
        ],
    ),
    # ablations: relabel_next, seed 0
    Claim(
        "its success rate stays between {} and {} over all {} epochs",
        lambda: (lambda rate: [f"{rate.min():.2f}", f"{rate.max():.2f}", str(len(rate))])(
            runs("ablations", "relabel_next", "conther_v1")[0]["success_rate"]
        ),
    ),
]


@dataclasses.dataclass(frozen=True)
class Allowed:
    """A phrase whose figures are not from the CSVs, why, and the committed file that holds them if one does."""

    phrase: str
    reason: str
    source: str | None = None


ALLOWED = [
    Allowed("+38.46", "the paper's CONTHER-v1 gain over the mean of the other four variants", STUDY_PY),
    Allowed("+28.21", "the paper's CONTHER-v1 gain over TD3+HER", STUDY_PY),
    Allowed("final-step success >= 0.9", "the threshold of the tables' last column, a definition", STUDY_PY),
    Allowed("at 0.7 % of a run's wall time", "measured by benchmarks/run_overhead.py on one machine, not a study's run"),
    Allowed("about 2.2x", "arithmetic: sampling noise shrinks as sqrt(50 / 10) = 2.24"),
    Allowed("success radii 0.05 and 0.02 m", "the regimes study's success thresholds, env settings", "studies/regimes.yml"),
    Allowed("polyak steps of 0.05", "TD3's tau, a hyperparameter", "hyperparams/sb3_td3_her.yml"),
    Allowed("mujoco 3.11", "a package version"),
    Allowed(
        "with rewards of -1 and gamma 0.98 a return lies between -50 and 0",
        "the task's reward and discount, and arithmetic: a sum of -gamma^t is at least -1 / (1 - gamma)",
    ),
    Allowed("in 0.1.0 (0.844 and 0.824)", "0.1.0's seed-0 run, which kept no per-epoch CSV", "docs/compare_reach_seed0.md"),
    Allowed(
        "CONTHER-v1 0.844, CONTHER-v0 0.846, TD3+HER 0.824, TD3 0.355, TD3+Context 0.228",
        "0.1.0's seed-0 table, which kept no per-epoch CSV",
        "docs/compare_reach_seed0.md",
    ),
]


@functools.cache
def claim_phrases() -> tuple[str, ...]:
    return tuple(claim.phrase() for claim in CLAIMS)


def _phrase_pattern(phrase: str) -> re.Pattern[str]:
    """``phrase`` as it may be wrapped across lines (any run of whitespace for a space)."""
    return re.compile(r"\s+".join(re.escape(word) for word in phrase.split()))


def _masked(text: str) -> str:
    """``text`` with the generated blocks, fenced code and inline code blanked out, offsets and newlines kept."""

    def blank(match: re.Match[str]) -> str:
        return re.sub(r"[^\n]", " ", match.group())

    for pattern in (BLOCK, re.compile(r"```.*?```", re.S), re.compile(r"`[^`\n]*`")):
        text = pattern.sub(blank, text)
    return text


def _named_studies(text: str) -> list[str]:
    return [name for name in STUDIES if f"`{name}`" in text or f"studies/{name}.yml" in text]


def _units(text: str, masked: str) -> list[tuple[int, int, str, list[str]]]:
    """The paragraphs, list items, table rows and headings outside the blocks: (start, end, section, studies it is about)."""
    units: list[tuple[int, int, str, list[str]]] = []
    section, section_scope = "(top of the page)", []
    start = None
    offset = 0

    def close(end: int) -> None:
        nonlocal start
        if start is not None:
            units.append((start, end, section, _named_studies(text[start:end]) or section_scope))
            start = None

    for line in masked.splitlines(keepends=True):
        stripped = line.strip()
        if not stripped or stripped.startswith(("- ", "|", "#")):
            close(offset)
        if stripped.startswith("#"):
            section, section_scope = stripped.lstrip("# "), _named_studies(text[offset : offset + len(line)])
        if stripped and start is None:
            start = offset
        if stripped.startswith("#"):
            close(offset + len(line))
        offset += len(line)
    close(offset)
    return units


def prose_problems(text: str) -> list[str]:
    """Every measured figure of ``text``'s prose that is not from the CSVs (the module's rule); empty when none."""
    masked = _masked(text)
    problems, covered = [], []
    for claim, phrase in zip(CLAIMS, claim_phrases(), strict=True):
        spans = [m.span() for m in _phrase_pattern(phrase).finditer(masked)]
        if not spans:
            problems.append(f"the prose should read {phrase!r}: so the CSVs give it (claim {claim.template!r})")
        covered += spans
    for allowed in ALLOWED:
        spans = [m.span() for m in _phrase_pattern(allowed.phrase).finditer(masked)]
        if not spans:
            problems.append(f"allowed phrase {allowed.phrase!r} ({allowed.reason}) is no longer in the prose: update ALLOWED")
        covered += spans
    for start, end, section, scope in _units(text, masked):
        for match in FIGURE.finditer(masked, start, end):
            if any(a <= match.start() and match.end() <= b for a, b in covered):
                continue
            figure = _normal(match.group())
            if any(figure in generated_figures(name) for name in scope):
                continue
            where = " ".join(text[max(start, match.start() - 60) : min(end, match.end() + 30)].split())
            about = f"the generated blocks of {', '.join(scope)}" if scope else "any generated block (it names no study)"
            problems.append(
                f"[{section[:60]}] {figure!r} in '...{where}...' is not in {about}, nor in a claim the test "
                "recomputes, nor allowed: take it from the CSVs, or add a CLAIMS or ALLOWED entry"
            )
    return problems


def results_problems(text: str) -> list[str]:
    """Everything wrong with ``text`` as docs/results.md: its blocks, then its prose."""
    return block_problems(text) + prose_problems(text)


def prose_figures(text: str) -> list[re.Match[str]]:
    """The measured figures of ``text``'s prose, with their offsets in ``text``."""
    return list(FIGURE.finditer(_masked(text)))


# -------------------------------------------------------------------------------------------------- tests


def test_the_allowed_figures_are_in_the_files_they_come_from() -> None:
    for allowed in ALLOWED:
        assert allowed.reason
        if allowed.source is not None:
            source = (ROOT / allowed.source).read_text()
            for figure in BARE.findall(allowed.phrase):
                assert figure in source, f"{allowed.phrase!r}: {figure} is not in {allowed.source}"


def test_every_figure_in_the_results_prose_comes_from_the_csvs() -> None:
    """
    Every decimal, signed number and interval of docs/results.md outside its blocks and code is written as the
    generated block of a study its paragraph names shows it, or sits in a CLAIMS phrase recomputed from the CSVs,
    or in an ALLOWED phrase with its reason; integers and versions are exempt (the module's docstring has the rule).
    """
    problems = prose_problems(DOCS.read_text())
    assert not problems, "\n".join(problems)


def added_problems(changed: str, checker: Callable[[str], list[str]] = results_problems) -> list[str]:
    """The problems ``checker`` finds in ``changed`` (docs/results.md's text, altered) and not in the committed page."""
    baseline = set(checker(DOCS.read_text()))
    return [problem for problem in checker(changed) if problem not in baseline]


def test_a_deleted_block_fails_and_says_how_to_restore_it() -> None:
    text = DOCS.read_text()
    begin, end = reports.DOCS_BEGIN.format(name="reach"), reports.DOCS_END.format(name="reach")
    problems = added_problems(text.split(begin)[0] + text.split(end, 1)[1])
    assert len(problems) == 1
    assert "no block for study reach" in problems[0]
    assert "python -m sb3_conther.study report studies/reach.yml --docs docs/results.md" in problems[0]


def test_an_added_or_missing_table_line_fails() -> None:
    text = DOCS.read_text()
    row = "| TQC+HER (MultiInputPolicy) | 1 (0) | 0.485 | 0.556 | not by epoch 25 (0/1) |\n"
    assert text.count(row) == 1
    extra = "| TQC+HER (MultiInputPolicy) | 1 (1) | 0.500 | 0.556 | not by epoch 25 (0/1) |"
    (problem,) = added_problems(text.replace(row, row + extra + "\n"))
    assert problem.startswith("study tqc: its block is not") and f"-{extra}" in problem.splitlines()
    (problem,) = added_problems(text.replace(row, ""))
    assert problem.startswith("study tqc: its block is not") and f"+{row.strip()}" in problem.splitlines()
    # The same line twice, and a line of the compute table moved: an order or a count, not only a set.
    (problem,) = added_problems(text.replace(row, row + row))
    assert problem.startswith("study tqc:")
    first, second = "| FetchReach-v4/sb3_tqc_her/seed_0 | 6.3 | 33 |\n", "| FetchReach-v4/sb3_tqc_her/seed_1 | 6.3 | 33 |\n"
    assert text.count(first + second) == 1
    (problem,) = added_problems(text.replace(first + second, second + first))
    assert problem.startswith("study tqc:")


def test_an_added_sentence_with_a_made_up_figure_fails() -> None:
    text = DOCS.read_text()
    anchor = "the paper's ranking holds, its gap over TD3+HER does not."
    assert text.count(anchor) == 1
    (problem,) = added_problems(text.replace(anchor, anchor + " The window adds 12.3 points."))
    assert "'12.3'" in problem and "generated blocks of actor_loss, decomposition, reach" in problem
    # Where a paragraph names no study, even a figure of the tables does not pass.
    (problem,) = added_problems(text.replace("## Where things stand", "The window adds 0.626.\n\n## Where things stand"))
    assert "'0.626'" in problem and "it names no study" in problem


def _changed(figure: str, steps: int = 1) -> str:
    """``figure`` (its first number) changed by ``steps`` tenths (units for an integer), written the same way."""
    number = BARE.search(figure.lstrip("[")) if figure.startswith("[") else BARE.match(figure)
    assert number is not None
    digits = number.group().lstrip("+-")
    places = len(digits.split(".")[1]) if "." in digits else 0
    value = float(number.group()) + steps * (0.1 if places else 1)
    sign = "+" if number.group().startswith("+") or (number.group().startswith("-") and value >= 0) else ""
    offset = figure.index(number.group())
    return figure[:offset] + f"{sign}{value:.{places}f}" + figure[offset + len(number.group()) :]


def test_changing_any_figure_of_the_prose_by_a_tenth_fails() -> None:
    text = DOCS.read_text()
    figures = prose_figures(text)
    assert len(figures) > 100
    passed = []
    for match in figures:
        # A change can land on another figure of the same block (0.185 -> 0.285 where a cell reads
        # 0.285), which no check can tell from a citation of it: a figure passes only if changes by
        # one, two and three tenths all get through.
        changes = (text[: match.start()] + _changed(match.group(), steps) + text[match.end() :] for steps in (1, 2, 3))
        if not any(added_problems(changed, prose_problems) for changed in changes):
            passed.append(f"{match.group()!r} -> {_changed(match.group())!r} in {text[match.start() - 40 : match.end()]!r}")
    assert not passed, "changed figures the check let through:\n" + "\n".join(passed)


def test_one_changed_figure_names_the_claim_it_breaks() -> None:
    text = DOCS.read_text()
    old = "ahead of its window of one by +2.5, +6.8 and +2.8 points"
    assert text.count(old) == 1
    # +9.87: two decimals, a value no block holds (their points have one), so no block covers it by chance.
    problems = added_problems(text.replace(old, old.replace("+6.8", "+9.87")))
    # The claim, then each figure its phrase no longer covers: the changed one and, not being in the block, its two
    # neighbours.
    assert problems[0].startswith("the prose should read 'ahead of its window of one by +2.5, +6.8 and +2.8 points")
    assert ["'+2.5'" in p for p in problems[1:]] == [True, False, False]
    assert "'+9.87'" in problems[2] and "'+2.8'" in problems[3]
