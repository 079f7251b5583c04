"""Studies: a declared grid of (task, env settings, variant, seed) runs, queued in a SQL database.

    python -m sb3_conther.study run studies/reach.yml                 # local: sqlite, one worker per core
    python -m sb3_conther.study run studies/reach.yml --workers 2 --storage postgresql://user@host/db
    python -m sb3_conther.study work studies/reach.yml --storage postgresql://user@host/db   # another machine
    python -m sb3_conther.study status studies/reach.yml
    python -m sb3_conther.study report studies/reach.yml --docs docs/results.md

``run`` queues the runs of a study file (``studies/*.yml``; or those ``--only`` selects) that have not
finished, in the queue or in the results, and starts workers that take them in the study's order. Each
trains (:class:`~sb3_conther.experiments.runs.Run`) in ``<runs>/<study>/<group>/<variant>/seed_<s>``,
checkpointed at every epoch end; once finished, its ``epochs.csv`` is copied to
``<results>/<group>/<variant>/seed_<s>.csv`` with a ``.json`` of its compute: the files a study keeps in git.

The queue (:mod:`~sb3_conther.experiments.run_queue`) is sqlite in ``<runs>/<study>`` by default, or a
PostgreSQL server several machines reach (``pip install 'sb3-conther[cluster]'``). A dead worker's run
goes back to its place in the queue once its beat is older than the grace period, a stopped one's
(Ctrl-C, SIGTERM) at once, and continues from its last epoch checkpoint (on any machine, with the run
folders on a shared file system). The training
process ends with its worker (:func:`sb3_conther.zoo.exit_with_parent`), and is stopped when its
worker loses the run or cannot reach the database for ``grace - heartbeat`` seconds.

``report`` (:mod:`~sb3_conther.experiments.report`) recomputes each group's table and figure (a factorial
study's cells, effects and contrasts) from the committed CSVs alone; ``--docs`` also rewrites the study's
block in a Markdown file, so that the published tables are the recomputed ones.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from fnmatch import fnmatchcase
from itertools import pairwise, product
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import yaml
from sqlalchemy.exc import OperationalError

from sb3_conther.data import HYPERPARAMS, STUDIES
from sb3_conther.experiments import runs as runner
from sb3_conther.experiments.provenance import cpu_model, library_versions, matmul_gflops, source_commit
from sb3_conther.experiments.report import read_results, report, update_docs, update_readme
from sb3_conther.experiments.run_queue import Claim, Heartbeat, RunQueue, worker_name
from sb3_conther.experiments.runs import VARIANTS, Run
from sb3_conther.protocol.checkpoint import latest_checkpoint

#: Algorithm per variant where it is not CONTHER (the paper's actor loss).
VARIANT_ALGOS = {key: variant.algo for key, variant in VARIANTS.items() if variant.algo != "conther"}
GROUP_KEYS = {"name", "task", "variants", "seeds", "env_kwargs", "epochs", "algo", "overrides", "reuse", "levels"}


@dataclass(frozen=True)
class Cell:
    """One run of a study."""

    group: str
    task: str
    variant: str
    seed: int
    algo: str
    epochs: int
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    #: rl_zoo3 ``--hyperparams`` entries (``key:value``) of this cell's group, after the study's own.
    overrides: tuple[str, ...] = ()

    @property
    def key(self) -> str:
        return f"{self.group}/{self.variant}/seed_{self.seed}"


@dataclass
class Study:
    """A study file: where its results go, the protocol, and its groups of runs."""

    name: str
    results: Path
    groups: list[dict[str, Any]]
    epochs: int | None = None
    episodes_per_epoch: int = 50
    eval_episodes: int = 10
    hyperparams: Path = HYPERPARAMS
    overrides: list[str] = field(default_factory=list)
    #: A factorial design: factor name -> its levels; each group names its ``levels`` (see :func:`factorial_report`).
    factors: dict[str, list[str]] = field(default_factory=dict)
    #: Pairs of groups whose difference the report gives, (ours, baseline).
    contrasts: list[tuple[str, str]] = field(default_factory=list)
    #: Linear contrasts beyond pairs, (label, {item: weight}): a difference of differences (an interaction), or
    #: one factor's effect at one level of another, each item a group or ``<group>/<variant>``.
    weighted_contrasts: list[tuple[str, dict[str, float]]] = field(default_factory=list)
    #: Groups whose runs another study already holds: group name -> that study's ``<results>/<group>`` folder.
    reused: dict[str, Path] = field(default_factory=dict)
    #: A run ends once final-step success has been at least ``solved_success`` for this many epochs in a row
    #: (None: every epoch).
    stop_when_solved: int | None = None
    solved_success: float = 1.0

    def complete(self, values: dict[str, np.ndarray], epochs: int) -> bool:
        """:func:`runs.complete` under this study's rule for a solved run."""
        return runner.complete(values, epochs, self.stop_when_solved, self.solved_success)

    def finished(self, folder: Path, epochs: int) -> bool:
        """:func:`runs.finished` under this study's rule for a solved run."""
        return runner.finished(folder, epochs, self.stop_when_solved, self.solved_success)

    def run_folder(self, runs: Path, cell: Cell) -> Path:
        """Where ``cell`` trains: ``<runs>/<study>/<group>/<variant>/seed_<s>``."""
        return runner.run_dir(runs / self.name / cell.group, cell.variant, cell.seed)

    def run(self, cell: Cell, threads: int = 1, progress: bool = False) -> Run:
        """The training process of ``cell`` under this study's protocol."""
        overrides = (*self.overrides, *cell.overrides)
        return Run(
            task=cell.task,
            variant=cell.variant,
            seed=cell.seed,
            algo=cell.algo,
            epochs=cell.epochs,
            hyperparams=self.hyperparams,
            episodes_per_epoch=self.episodes_per_epoch,
            eval_episodes=self.eval_episodes,
            env_kwargs=cell.env_kwargs,
            overrides=overrides,
            stop_when_solved=self.stop_when_solved,
            solved_success=self.solved_success,
            threads=threads,
            progress=progress,
        )

    def group_results(self, group: str) -> Path:
        """The folder of a group's CSVs: ``<results>/<group>``, or the other study's folder it reuses."""
        return self.reused.get(group, self.results / group)

    def results_csv(self, cell: Cell) -> Path:
        """Where ``cell``'s epochs CSV is kept in the results (the files in git)."""
        return self.group_results(cell.group) / cell.variant / f"seed_{cell.seed}.csv"

    @classmethod
    def load(cls, path: str | Path) -> Study:
        """Read and check a study file; every mistake is reported with what to change."""
        path, root = Path(path), None
        by_name = path.parent == Path(".") and path.suffix in ("", ".yml", ".yaml")
        if not path.is_file() and by_name and (STUDIES / f"{path.stem}.yml").is_file():
            # A study shipped in the package, by name (`study run reach`): its paths start at the current folder.
            path, root = STUDIES / f"{path.stem}.yml", Path.cwd()
        if not path.is_file():
            names = sorted(p.stem for p in STUDIES.glob("*.yml"))
            raise FileNotFoundError(f"no study file {path}; give a path, or the name of one the package ships: {names}")
        spec = yaml.safe_load(path.read_text()) or {}
        if not isinstance(spec, dict):
            raise ValueError(f"{path}: a study file is a mapping with keys {sorted(STUDY_KEYS)}")
        unknown = set(spec) - STUDY_KEYS
        if unknown:
            raise ValueError(f"{path}: unknown keys {sorted(unknown)}; a study file has {sorted(STUDY_KEYS)}")
        for key in ("study", "results", "groups"):
            if key not in spec:
                raise ValueError(f"{path}: missing '{key}' (a study needs a name, a results folder and groups of runs)")
        if root is None:
            root = path.resolve().parent.parent  # studies/<file> -> the checkout; relative paths start there
            if (root / "__init__.py").is_file():
                root = Path.cwd()  # the installed package's own copy, given by its path: never write into it
        # Relative paths start at root (joined to root, an absolute path stays as it is).
        study = cls(
            name=str(spec["study"]),
            results=root / spec["results"],
            groups=list(spec["groups"]),
            epochs=spec.get("epochs"),
            episodes_per_epoch=int(spec.get("episodes_per_epoch", 50)),
            eval_episodes=int(spec.get("eval_episodes", 10)),
            hyperparams=root / spec.get("hyperparams", HYPERPARAMS),
            overrides=[str(item) for item in spec.get("overrides", [])],
            factors={str(name): [str(level) for level in levels] for name, levels in (spec.get("factors") or {}).items()},
            stop_when_solved=spec.get("stop_when_solved"),
            solved_success=float(spec.get("solved_success", 1.0)),
        )
        for group in study.groups:
            if isinstance(group, dict) and group.get("reuse"):
                study.reused[str(group.get("name", group.get("task")))] = root / str(group["reuse"])
        study.cells()  # checks the groups
        for pair in spec.get("contrasts") or []:
            weighted = isinstance(pair, dict)
            if weighted and not (
                set(pair) == {"name", "weights"} and isinstance(pair["weights"], dict) and len(pair["weights"]) >= 2
            ):
                raise ValueError(
                    f"{path}: a weighted contrast is {{name: <label>, weights: {{<group or group/variant>: <weight>, ...}}}} "
                    f"with two or more items; got {pair!r}"
                )
            if not weighted and not (isinstance(pair, list) and len(pair) == 2):
                raise ValueError(
                    f"{path}: a contrast is a pair [ours, baseline] of groups or group/variant, or a weighted one "
                    f"{{name, weights}}; got {pair!r}"
                )
            for item in map(str, pair["weights"] if weighted else pair):
                try:
                    study.contrast_runs(item)
                except ValueError as error:
                    raise ValueError(f"{path}: {error}") from None
            if weighted:
                weights = {str(item): float(weight) for item, weight in pair["weights"].items()}
                study.weighted_contrasts.append((str(pair["name"]), weights))
            else:
                study.contrasts.append((str(pair[0]), str(pair[1])))
        return study

    def contrast_runs(self, item: str) -> tuple[str, str]:
        """The (group, variant) a contrast item names: ``<group>/<variant>``, or a group of one variant."""
        group, _, variant = item.partition("/")
        variants = self.group_variants(group)
        if variant not in variants if variant else len(variants) != 1:
            raise ValueError(
                f"contrast item {item!r} names no run set: give a group with one variant, or "
                f"<group>/<variant>, from groups {sorted({cell.group for cell in self.cells()})}"
            )
        return group, variant or variants[0]

    def group_epochs(self, group: str) -> int:
        """The epochs of a group's runs."""
        return next(cell.epochs for cell in self.cells() if cell.group == group)

    def group_variants(self, group: str) -> list[str]:
        """The variants a group declares, in its order."""
        return list(dict.fromkeys(cell.variant for cell in self.cells() if cell.group == group))

    def group_runs_of(self, group: str, epochs: int | None = None, variants: Sequence[str] | None = None) -> Any:
        """:func:`read_results` of the group's declared variants (or ``variants``) and seeds, under the study's rules."""
        declared = [cell for cell in self.cells() if cell.group == group]
        seeds, variants = sorted({cell.seed for cell in declared}), variants or self.group_variants(group)
        folder, epochs = self.group_results(group), epochs or declared[0].epochs
        return read_results(folder, epochs, variants, self.stop_when_solved, seeds, self.solved_success)

    def cells(self) -> list[Cell]:
        """Every run the groups declare, checked, seed-major: each group's first seeds, then the next."""
        ranked: list[tuple[int, Cell]] = []
        names: set[str] = set()
        for index, group in enumerate(self.groups):
            where = f"study {self.name}, group {index + 1}"
            if not isinstance(group, dict) or "task" not in group:
                raise ValueError(f"{where}: a group is a mapping with at least 'task' (keys: {sorted(GROUP_KEYS)})")
            unknown = set(group) - GROUP_KEYS
            if unknown:
                raise ValueError(f"{where}: unknown keys {sorted(unknown)}; a group has {sorted(GROUP_KEYS)}")
            task, name = str(group["task"]), str(group.get("name", group["task"]))
            epochs = group.get("epochs", self.epochs) or runner.PAPER_EPOCHS.get(task, 20)
            env_kwargs = tuple(sorted((group.get("env_kwargs") or {}).items()))
            overrides = group.get("overrides") or []
            if not isinstance(overrides, list) or not all(isinstance(item, str) and ":" in item for item in overrides):
                raise ValueError(
                    f"{where}: 'overrides' is a list of rl_zoo3 hyperparameters as 'key:value' strings, "
                    f'e.g. ["gamma:0.95"]; got {overrides!r}'
                )
            variants = list(group.get("variants", ["conther_v1", "td3_her"]))
            levels = group.get("levels") or {}
            if self.factors and (set(levels) != set(self.factors) or not isinstance(levels, dict)):
                raise ValueError(
                    f"{where}: 'levels' names a level of every factor ({', '.join(self.factors)}), e.g. "
                    f"{ {name: values[0] for name, values in self.factors.items()} }; got {levels!r}"
                )
            if self.factors and name in names:
                raise ValueError(f"{where}: in a factorial study a group is one cell: name '{name}' is taken already")
            names.add(name)
            if self.factors and len(variants) != 1:
                raise ValueError(f"{where}: in a factorial study a group is one cell: give it one variant, got {variants}")
            if group.get("reuse") and (group.get("overrides") or group.get("algo")):
                raise ValueError(
                    f"{where}: a group that reuses another study's runs trains nothing: drop its overrides and algo"
                )
            for variant in variants:
                if not (self.hyperparams / f"{variant}.yml").is_file():
                    found = sorted(p.stem for p in self.hyperparams.glob("*.yml"))
                    raise ValueError(f"{where}: no hyperparams/{variant}.yml for variant '{variant}'; variants: {found}")
            # Seed-major: every variant at a seed before the next seed (in the file's variant order), so that a
            # study stopped part-way compares all its variants on the same seeds.
            for (rank, seed), variant in product(enumerate(group.get("seeds", [0, 1, 2])), variants):
                algo = str(group.get("algo", VARIANT_ALGOS.get(variant, "conther")))
                ranked.append((rank, Cell(name, task, variant, int(seed), algo, int(epochs), env_kwargs, tuple(overrides))))
        # Seed-major across groups too; the sort is stable: groups and variants keep the file's order.
        cells = [cell for _, cell in sorted(ranked, key=lambda item: item[0])]
        repeated = sorted(key for key, count in Counter(cell.key for cell in cells).items() if count > 1)
        if repeated:
            raise ValueError(
                f"study {self.name}: runs {repeated} are declared twice; give groups of the same task with "
                "different env settings their own 'name'"
            )
        return cells


#: A study file's keys: :class:`Study`'s fields, ``study`` for its name (``reused`` comes from the groups).
STUDY_KEYS = {"study", *(f.name for f in fields(Study))} - {"name", "reused"}


def default_storage(study: Study, runs: Path) -> str:
    folder = (runs / study.name).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{folder / 'study.db'}"


def open_queue(study: Study, storage: str, heartbeat: float | None = None, grace: float | None = None) -> RunQueue:
    """The queue of ``study``'s runs on ``storage`` (its heartbeat and grace stored with it the first time)."""
    return RunQueue(storage, study.name, heartbeat, grace)


def committed(study: Study, cell: Cell) -> bool:
    """Whether the results already hold every epoch of ``cell``: the run is done, wherever it ran."""
    path = study.results_csv(cell)
    return path.is_file() and study.complete(runner.read_epochs(path), cell.epochs)


def select(study: Study, only: Sequence[str] | None) -> list[Cell]:
    """The study's runs whose keys match one of the ``only`` patterns (fnmatch; all runs without any)."""
    cells = study.cells()
    if not only:
        return cells
    chosen = [cell for cell in cells if any(fnmatchcase(cell.key, pattern) for pattern in only)]
    if not chosen:
        examples = ", ".join(cell.key for cell in cells[:3])
        raise ValueError(
            f"--only {' '.join(only)} matches none of study {study.name}'s {len(cells)} runs; a run's key is "
            f"<group>/<variant>/seed_<s>, e.g. {examples} (patterns like '*/conther_v1/*' or '*/seed_2')"
        )
    return chosen


def staged(path: Path, token: int | None = None) -> Path:
    """
    Where a run's result file waits until the queue has marked the run complete.

    ``seed_0.csv.claim-3.pending`` for the worker holding claim 3, so that no attempt moves in or deletes
    another's; ``seed_0.csv.pending`` for a run trained outside a queue.
    """
    return path.with_name(f"{path.name}{'' if token is None else f'.claim-{token}'}.pending")


def _write_synced(path: Path, text: str) -> None:
    """
    Write ``text`` to ``path`` whole or not at all, and onto the disk with its folder's entry.

    Staged files must survive a crash after the run is complete, and a reader never sees half a file.
    """
    part = path.with_name(path.name + ".part")
    with part.open("w") as file:
        file.write(text)
        file.flush()
        os.fsync(file.fileno())
    os.replace(part, path)
    _sync_folder(path.parent)


def _sync_folder(folder: Path) -> None:
    """Put ``folder``'s entries (a file made or moved in) onto the disk; where folders cannot be opened, nothing."""
    try:
        handle = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(handle)
    except OSError:
        pass
    finally:
        os.close(handle)


def _move_in(written: Path, token: int | None) -> bool:
    """
    Move the staged JSON, then the CSV (what says the run is in the results), into place.

    Whether this call moved the CSV: another process on this disk (a :func:`recover`) may have moved
    them first, and then nothing is lost.
    """
    json_path = written.with_suffix(".json")
    with contextlib.suppress(FileNotFoundError):
        os.replace(staged(json_path, token), json_path)
    try:
        os.replace(staged(written, token), written)
    except FileNotFoundError:
        return False
    finally:
        _sync_folder(written.parent)
    return True


def recover(study: Study, queue: RunQueue) -> list[str]:
    """
    Move in the results a dead worker left staged for a run the queue holds complete; clear dead attempts'.

    A worker stages a finished run's CSV and JSON under its claim, marks the run complete, then moves
    them in. One that died between the last two steps left them staged: they come in here, with nothing
    trained again, on the machine (the checkout) that ran the run. Staged files of an attempt that can
    no longer complete (its claim was taken or given back, or the results hold the run) are deleted.
    Returns the keys of the runs this call moved in.
    """
    rows, moved = queue.rows(), []
    for cell in study.cells():
        written = study.results_csv(cell)
        row = rows.get(cell.key)
        prefix = f"{written.name}.claim-"
        found = sorted(written.parent.glob(f"{prefix}*.pending")) if row is not None else []
        done = bool(found) and committed(study, cell)
        for path in found:
            name = path.name.removeprefix(prefix).removesuffix(".pending")
            if row is None or not name.isdigit():
                continue
            token = int(name)
            held = row["claim"] == token
            try:  # another process on this disk may move or delete the same files meanwhile: then skip them
                if held and row["state"] == "complete" and not done:
                    if study.complete(runner.read_epochs(path), cell.epochs):
                        if _move_in(written, token):  # not if another recover() moved them first
                            moved.append(cell.key)
                        done = True  # any other attempt's files are stale now
                elif done or row["claim"] > token or (held and row["state"] in ("waiting", "failed")):
                    for stale in (path, staged(written.with_suffix(".json"), token)):
                        stale.unlink(missing_ok=True)
            except FileNotFoundError:
                continue
    return moved


def enqueue(study: Study, queue: RunQueue, only: Sequence[str] | None = None) -> list[str]:
    """
    Queue every run (of those ``only`` selects) that is neither finished nor in the queue; return their keys.

    A run is finished when the results hold all its epochs: a new machine queues only what the CSVs lack.
    Runs another study holds (``reuse``) are never queued; failed runs are queued again. Results left
    staged by a worker that died after completing its run are moved in first (:func:`recover`).
    """
    recover(study, queue)
    ranks = {cell.key: rank for rank, cell in enumerate(study.cells())}
    wanted = [cell.key for cell in select(study, only) if cell.group not in study.reused and not committed(study, cell)]
    return queue.enqueue(wanted, ranks)


#: One line per start of a run, in its folder: the epoch it continued from and the library versions.
STARTS = "starts.jsonl"
#: The compute of a run's training, in its folder, copied into the results beside its CSV.
COMPUTE = "compute.json"


def record_start(folder: Path, from_epoch: int) -> dict[str, Any]:
    """
    Add a line for this start of the run in ``folder`` and return it: the epoch it continues from, the library
    versions, the CPU and the source commit.
    """
    start = {"from_epoch": from_epoch, "versions": library_versions(), "cpu": cpu_model(), "commit": source_commit()}
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / STARTS).open("a") as file:
        file.write(json.dumps(start) + "\n")
    return start


def _starts(folder: Path) -> list[dict[str, Any]]:
    path, starts = folder / STARTS, []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            start = json.loads(line)
            if isinstance(start.get("from_epoch"), int) and isinstance(start.get("versions"), dict):
                starts.append(start)
        except (ValueError, AttributeError):  # a line cut short by a crash, or not a start: skip it
            continue
    return starts


def earlier_starts(folder: Path) -> list[dict[str, Any]]:
    """
    The starts before the last whose epochs the run kept, when any of them ran under other versions than the last.

    A start from epoch 0 begins the run anew, so the starts before it left nothing in its results; a
    start kept epochs when the next one continued from a later epoch (one that died before its first
    checkpoint kept none). Empty when every kept start had the last one's versions.
    """
    starts = _starts(folder)
    if starts and starts[0]["from_epoch"] > 0:  # begun by a version that recorded no starts
        starts.insert(0, {"from_epoch": 0, "versions": {}})
    fresh = max((index for index, start in enumerate(starts) if start["from_epoch"] == 0), default=0)
    run = starts[fresh:]
    kept = [start for start, after in pairwise(run) if after["from_epoch"] > start["from_epoch"]]
    return kept if any(start["versions"] != run[-1]["versions"] for start in kept) else []


def run_cell(
    study: Study,
    cell: Cell,
    runs: Path,
    threads: int = 1,
    should_stop: Callable[[], str | None] | None = None,
    publish: Callable[[float], bool] | None = None,
    progress: bool = False,
    say: Callable[[str], None] | None = None,
    token: int | None = None,
) -> float:
    """
    Train (or continue, or keep) one run, copy its CSV into the results, return its last-5 success rate.

    :param runs: The folder of the study's run folders (``--runs``).
    :param should_stop: Polled while the run trains; a reason stops the training (``runs.RunStopped``).
    :param publish: Called with the success rate once the run has finished and its CSV is staged beside the
        results (:func:`staged`); True moves it in, False leaves it to :func:`recover` (a worker that may no
        longer hold the run).
    :param progress: Train in the foreground, with rl_zoo3's progress bar.
    :param say: Told what became of the run (trained, kept).
    :param token: The queue claim it is trained under, in the names of its staged files (:func:`staged`).
    """
    if cell.group in study.reused:
        raise RuntimeError(f"{cell.key} reuses the runs in {study.reused[cell.group]}; train it in the study that holds them")
    run, folder, written = study.run(cell, threads, progress), study.run_folder(runs, cell), study.results_csv(cell)
    if committed(study, cell) and not study.finished(folder, cell.epochs):
        # Queued before its CSV came in from elsewhere (another machine, a pull): the results decide.
        value = float(np.mean(runner.read_epochs(written)["success_rate"][-5:]))
        if publish is not None:
            publish(value)
        return value
    latest = latest_checkpoint(folder / "checkpoints", verbose=0)  # the epoch it continues from: epoch_<n>, whole
    resumes_from = int(latest.name.removeprefix("epoch_")) if latest is not None else 0
    # A finished run is kept, not started again: its record of starts stays as it is.
    kept = study.finished(folder, cell.epochs)
    this_start = None if kept else record_start(folder, resumes_from)
    gflops = matmul_gflops()
    start = time.perf_counter()
    message = run.train(folder, should_stop)
    wall = time.perf_counter() - start
    if say is not None:
        say(message)
    found = runner.find_epochs(folder)
    values = runner.read_epochs(found) if found is not None else {}
    if found is None or not study.complete(values, cell.epochs):
        raise RuntimeError(f"{cell.key}: {len(values.get('epoch', []))} of {cell.epochs} epochs after training; see {folder}")
    value = float(np.mean(values["success_rate"][-5:]))
    compute = written.with_suffix(".json")
    if this_start is not None or not (folder / COMPUTE).is_file():
        # A resumed run's wall time covers the epochs after its checkpoint only: say how many.
        epochs = len(values["epoch"])
        info: dict[str, Any] = {"wall_s": round(wall, 1), "matmul_gflops": round(gflops, 1), "torch_threads": threads}
        info["epochs"] = epochs
        starts = _starts(folder)
        # A kept run trained nothing here: its training's process died before it could say how long it took.
        timed = 0 if kept else epochs - resumes_from
        last = this_start or (starts[-1] if starts else {})
        info.update(epochs_timed=timed, versions=last.get("versions", {}))
        # The machine and the code of the start the wall time covers (runs begun before 0.5.0 recorded neither).
        info.update({key: last[key] for key in ("cpu", "commit") if key in last})
        earlier = earlier_starts(folder)
        if earlier:  # its first epochs ran under other versions: say which, and from where
            info["earlier_starts"] = earlier
        info_text = json.dumps(info) + "\n"
        if this_start is not None:  # the compute of a training; a kept run of an older version has none to keep
            _write_synced(folder / COMPUTE, info_text)
    else:
        info_text = (folder / COMPUTE).read_text()
    # Staged first, moved in once published: a worker that dies between the two leaves them for recover().
    written.parent.mkdir(parents=True, exist_ok=True)
    # The CSV first: recover() looks for staged CSVs, and deletes a dead attempt's JSON with its CSV.
    _write_synced(staged(written, token), found.read_text())
    if this_start is not None or not compute.is_file():  # a kept run's results keep the compute of its training
        _write_synced(staged(compute, token), info_text)
    if publish is not None and not publish(value):
        # Left staged: the completion may have committed with its reply lost. recover() moves them in if
        # the run is complete under this claim, and deletes them once the claim is another's.
        return value
    _move_in(written, token)
    return value


def work(
    study: Study,
    storage: str,
    runs: Path,
    heartbeat: float | None = None,
    grace: float | None = None,
    poll: float = 5.0,
    only: Sequence[str] | None = None,
) -> int:
    """
    Take runs (of those ``only`` selects) until none waits or runs; return how many this worker finished.

    With nothing to take, a worker waits while others run: one of their runs may go stale and come back.
    """
    queue = open_queue(study, storage, heartbeat, grace)
    cells = {cell.key: cell for cell in study.cells()}
    keys = [cell.key for cell in select(study, only)] if only else None
    owner = worker_name()
    done, claim = 0, None
    try:
        while True:
            try:
                queue.reap()
                recover(study, queue)  # what a worker dead after completing left staged; dead attempts' files go
                claim = queue.claim(owner, keys)
                idle = claim is None and queue.count("running", keys=keys) > 0
            except OperationalError as error:  # the database is out of reach: wait for it, holding nothing
                print(f"[{study.name}] {owner}: the queue is out of reach ({type(error).__name__}); retrying", flush=True)
                time.sleep(poll)
                continue
            if claim is None:
                if not idle:
                    return done
                time.sleep(poll)
            elif claim.key not in cells:
                queue.fail(claim, f"the queue holds {claim.key}, which {study.name}'s study file no longer declares")
            else:
                print(f"[{study.name}] {claim.key}: started (claim {claim.token}, {owner})", flush=True)
                done += _train_claimed(study, queue, claim, cells[claim.key], runs)
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM in a worker process; any training has been stopped (runs._wait)
        if claim is not None:  # the run it holds, if any (a finished one is no longer held: nothing happens)
            try:
                if queue.release(claim):
                    print(f"[{study.name}] {claim.key}: interrupted; given back to the queue", flush=True)
            except OperationalError:
                print(f"[{study.name}] {claim.key}: interrupted; the queue is out of reach, so the run comes back "
                      "once the grace period has passed", flush=True)  # fmt: skip
        raise


def _train_claimed(study: Study, queue: RunQueue, claim: Claim, cell: Cell, runs: Path) -> bool:
    """Train the run ``claim`` holds, beating meanwhile; whether it finished and its results were written."""
    folder = study.run_folder(runs, cell)
    beats = Heartbeat(queue, claim, progress=lambda: epochs_done(folder))
    published: list[bool] = []

    def publish(value: float) -> bool:
        # Complete only while the claim is this worker's: then, and only then, its results are written.
        # A database out of reach is tried again until the claim would be lost (the deadline still runs
        # with the beats stopped; a beat after the completion would find the run no longer running).
        beats.stop()
        while beats.lost() is None:
            try:
                published.append(queue.complete(claim, value))
                return published[-1]
            except OperationalError:
                time.sleep(queue.heartbeat / 2)  # as often as the beats would be sent
        published.append(False)
        return False

    try:
        value = run_cell(study, cell, runs, should_stop=beats.lost, publish=publish, token=claim.token)
    except runner.RunStopped as stopped:
        print(f"[{study.name}] {claim.key}: stopped, {stopped}; nothing of it is written to the results", flush=True)
        return False
    except RuntimeError as error:
        with contextlib.suppress(OperationalError):  # the database is out of reach: the run is reaped and tried again
            queue.fail(claim, str(error))
        print(f"[{study.name}] {claim.key}: failed: {error}", flush=True)
        return False
    finally:
        beats.stop()
    if published and published[-1]:
        print(f"[{study.name}] {claim.key}: finished, last-5 success rate {value:.3f}", flush=True)
        return True
    print(
        f"[{study.name}] {claim.key}: trained, but the run was no longer this worker's, or the queue could not be told: "
        "its results stay staged until the queue shows whose they are",
        flush=True,
    )
    return False


def epochs_done(folder: Path) -> int:
    """How many epochs the run in ``folder`` has finished (its newest start's ``epochs.csv``; 0 with none)."""
    found = runner.find_epochs(folder)
    return len(runner.read_epochs(found).get("epoch", [])) if found is not None else 0


def status(study: Study, storage: str, runs: Path | None = None) -> str:
    """One line per run: its queue state (and who holds it), and for a run not finished, its epochs done (its folder
    under ``runs`` or its holder's beats say)."""
    rows = RunQueue.peek(storage, study.name)
    lines = []
    complete = 0
    for cell in study.cells():
        row = rows.get(cell.key, {"state": "not queued"})
        name = row["state"]
        if name == "running":
            name += f" ({row['owner']}, claim {row['claim']})"
        if not name.startswith("complete") and committed(study, cell):
            where = "in the results" if cell.group not in study.reused else f"in {study.reused[cell.group]}"
            name = f"complete (its CSV is {where}, {cell.epochs} epochs)"
        elif name == "complete" and not committed(study, cell):  # finished on another machine, or lost there
            name += " (its CSV is not in the results here: see the checkout that ran it)"
        elif not name.startswith("complete"):
            # Its folder here, or its holder's last beat (a run on another machine): a stopped run continues from here.
            done = max(epochs_done(study.run_folder(runs, cell)) if runs is not None else 0, row.get("epochs") or 0)
            if done:
                name += f", {done} of {cell.epochs} epochs"
        complete += name.startswith("complete")
        lines.append(f"{cell.key}: {name}")
    return "\n".join([*lines, f"{complete} of {len(lines)} runs finished"])


def check_tasks(study: Study) -> None:
    """Make and reset every task of the study once, so that a task this venv cannot run fails here, not per run."""
    for task, env_kwargs in sorted({(cell.task, cell.env_kwargs) for cell in study.cells()}, key=repr):
        try:
            env = gym.make(task, **dict(env_kwargs))
            env.reset(seed=0)
            env.close()
        except Exception as error:
            hint = ""
            if task.startswith("Fetch") and tuple(int(p) for p in mujoco.__version__.split(".")[:2]) >= (3, 12):
                hint = (
                    f" gymnasium-robotics' Fetch tasks need mujoco < 3.12 (this venv has {mujoco.__version__}): "
                    f"run `make setup-fetch`, then `.venv-fetch/bin/python -m sb3_conther.study ...`."
                )
            problem = f"{type(error).__name__}: {error}"
            raise RuntimeError(f"study {study.name}: {task} does not run here ({problem}).{hint}") from error


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=["run", "work", "status", "report"])
    parser.add_argument(
        "study", type=Path, help="a study file, e.g. studies/reach.yml, or the name of one the package ships (reach)"
    )
    parser.add_argument("--runs", type=Path, default=Path("runs/studies"), help="folder of the run folders and checkpoints")
    parser.add_argument("--storage", help="SQLAlchemy URL of the queue (default: sqlite in --runs)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="run: workers started here")
    parser.add_argument("--heartbeat", type=float, help="seconds between a worker's beats (stored with the study; default 60)")
    parser.add_argument(
        "--grace",
        type=float,
        help="seconds without a beat before a run goes to another worker (stored with the study; default 5 heartbeats)",
    )
    parser.add_argument("--docs", type=Path, help="report: also rewrite the study's block in this file")
    parser.add_argument("--readme", type=Path, help="report: also rewrite the study's table in this file")
    parser.add_argument(
        "--only",
        nargs="+",
        metavar="PATTERN",
        help="run: queue and train only the runs whose key (<group>/<variant>/seed_<s>) matches a pattern, e.g. "
        "'*/seed_2'; work: take only those",
    )
    args = parser.parse_args(argv)
    try:
        study = Study.load(args.study)
        select(study, args.only)
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    if args.command in ("run", "work"):
        try:
            check_tasks(study)
        except RuntimeError as error:
            raise SystemExit(str(error)) from None
    storage = args.storage or default_storage(study, args.runs)
    if args.command == "report":
        text = report(study)
        if args.docs is not None:
            update_docs(study, text, args.docs)
        if args.readme is not None:
            update_readme(study, args.readme)
        print(text)
        return
    if args.command == "status":
        print(status(study, storage, args.runs))
        return
    try:
        queue = open_queue(study, storage, args.heartbeat, args.grace)
    except (ValueError, RuntimeError) as error:  # other settings; a queue this user may not bring up to date
        raise SystemExit(str(error)) from None
    for signum in (signal.SIGINT, signal.SIGTERM):  # a worker that is terminated gives its run back, as on Ctrl-C
        signal.signal(signum, _interrupt)
    if args.command == "work":
        try:
            finished = work(study, storage, args.runs, only=args.only)
        except KeyboardInterrupt:
            raise SystemExit(130) from None
        print(f"[{study.name}] worker {worker_name()}: {finished} runs finished")
        return
    added = enqueue(study, queue, args.only)
    print(
        f"[{study.name}] queued {len(added)} runs on {storage} (beats every {queue.heartbeat:g} s, grace {queue.grace:g} s); "
        f"starting {args.workers} workers"
    )
    worker = [sys.executable, "-m", "sb3_conther.study", "work", str(args.study), "--runs", str(args.runs)]
    worker += ["--storage", storage, *(["--only", *args.only] if args.only else [])]
    processes = [subprocess.Popen(worker) for _ in range(max(1, args.workers))]
    try:
        codes = [process.wait() for process in processes]
    except KeyboardInterrupt:
        for process in processes:
            if process.poll() is None:
                process.terminate()  # a worker given Ctrl-C too is already giving its run back: no harm
        deadline = time.monotonic() + 60  # its training stops within 5 s; then one write to the queue
        for process in processes:  # one still running by then is killed: its run comes back after the grace period
            runner.stop(process, grace=max(0.0, deadline - time.monotonic()))
        raise SystemExit(
            f"[{study.name}] stopped; each worker said above what became of its run. Runs continue from their "
            "last epoch checkpoint: run the same command again to continue"
        ) from None
    print(report(study))
    print(status(study, storage, args.runs))
    if any(codes):
        raise SystemExit(f"a worker exited with {codes}; run the same command again to continue")


def _interrupt(signum: int, frame: Any) -> None:
    """
    SIGTERM as Ctrl-C: the run in training is stopped and given back to the queue (``_train_claimed``).

    Once: ``run``'s SIGTERM to a worker that Ctrl-C reached too must not cut short the stopping of the
    first. A second Ctrl-C ends the process at once (its run then comes back after the grace period).
    """
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # but a second Ctrl-C ends the process at once
    raise KeyboardInterrupt


if __name__ == "__main__":
    main()
