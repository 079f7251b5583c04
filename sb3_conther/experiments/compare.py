"""The paper's comparison as one command: a one-group study of variants x seeds, run here, then its report.

    python -m sb3_conther.compare --env UR3Reach-v0 --seeds 0 1 2            # all five variants
    python -m sb3_conther.compare --env UR3Reach-v0 --variants conther_v1 --seeds 0 --progress

The comparison is a study (:mod:`sb3_conther.experiments.study`) named after ``--out`` whose one group
is the task, run here without a queue: its runs train in ``<out>/<env>/<variant>/seed_<s>``, ``--jobs``
at a time, each on one torch thread; a finished run is kept and a partial one continues from its last
epoch checkpoint. Finished runs' CSVs go to ``<results>/<env>/<variant>/seed_<s>.csv`` (``--export``,
default ``<out>/results``), the studies' layout, and the report is the study's, from those CSVs alone:
``<out>/<env>_summary.md`` (the group's table, with CONTHER-v1's gains, which the paper gives as +38.46
over the mean of the other four and +28.21 over TD3+HER) and ``<out>/<env>_comparison.png`` (the
paper's panels per epoch: actor loss, critic loss, mean reward and success rate, mean and 95 % band).
"""

from __future__ import annotations

import argparse
import ast
import functools
import os
import shlex
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from sb3_conther.data import HYPERPARAMS
from sb3_conther.experiments import report as reports
from sb3_conther.experiments import runs as runner
from sb3_conther.experiments import study as studies
from sb3_conther.experiments.runs import PAPER_VARIANTS, VARIANTS
from sb3_conther.protocol.checkpoint import checked, latest_checkpoint


def comparison(args: argparse.Namespace, results: Path) -> studies.Study:
    """The comparison's one-group study (the group is the task) with its results in ``results``."""
    bad = [item for item in args.env_kwargs or [] if ":" not in item]
    if bad:
        raise ValueError(f"--env-kwargs takes KEY:VALUE items, as rl_zoo3's, e.g. max_joint_acceleration:None; got {bad}")
    env_kwargs = {key: _literal(value) for key, value in (item.split(":", 1) for item in args.env_kwargs or [])}
    group = dict(name=args.env, task=args.env, variants=list(args.variants), seeds=list(args.seeds))
    group.update(epochs=args.epochs, env_kwargs=env_kwargs)
    if args.algo != "conther":
        group["algo"] = args.algo
    return studies.Study(
        name=args.out.name,
        results=results,
        groups=[group],
        episodes_per_epoch=args.episodes_per_epoch,
        eval_episodes=args.eval_episodes,
        hyperparams=args.hyperparams,
        overrides=[f"buffer_size:{args.buffer_size}"] if args.buffer_size else [],
        stop_when_solved=args.stop_when_solved,
        solved_success=args.solved_success,
    )


def resumes_from(folder: Path) -> int:
    """
    The epoch the same command continues the run in ``folder`` from: its newest whole checkpoint's. A run stopped
    while it wrote a checkpoint has that epoch's row in epochs.csv already, and continues from the one before.
    """
    latest = latest_checkpoint(folder / "checkpoints", verbose=0)
    return checked(latest) if latest is not None else studies.epochs_done(folder)


class _Expression(str):
    """An ``--env-kwargs`` value that is no Python literal (``dict(x=1)``): given to rl_zoo3 as written, to evaluate."""

    def __repr__(self) -> str:
        return str(self)


def _literal(value: str) -> object:
    """An ``--env-kwargs`` value: a Python literal, else the expression as written."""
    try:
        return ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return _Expression(value)


def write_report(study: studies.Study, out: Path, last: int) -> tuple[Path, Path | None, str, dict[str, list[Any]]]:
    """
    The group's table into ``<out>/<env>_summary.md`` and the paper's panels into ``<out>/<env>_comparison.png``.

    :return: The two paths, the table, and the finished runs per variant label that the figure drew.
    """
    (cell, *_) = study.cells()
    table, _ = reports.group_table(study, cell.group, cell.task, cell.epochs, last)
    path = out / f"{cell.task}_summary.md"
    path.write_text(table + "\n")
    curves = reports.variant_curves(study.group_runs_of(cell.group)[0])
    title = f"{cell.task}: mean over seeds, 95 % bootstrap band"
    figure = out / f"{cell.task}_comparison.png"
    return path, reports.plot_curves(study, curves, title, figure, panels=reports.PAPER_PANELS, x="epoch"), table, curves


def _train(study: studies.Study, cells: list[studies.Cell], args: argparse.Namespace) -> None:
    """
    Train the runs, ``--jobs`` at a time. Ctrl-C stops them all (each at its last epoch checkpoint), says where each
    stopped and that the same command continues, and exits with 130, as a shell does for an interrupted command.
    """
    interrupted = threading.Event()
    train = functools.partial(
        studies.run_cell,
        study,
        runs=args.out.parent,
        threads=args.threads,
        progress=args.progress,
        say=functools.partial(print, flush=True),
        should_stop=lambda: "interrupted" if interrupted.is_set() else None,
    )
    pool = ThreadPoolExecutor(max_workers=max(1, args.jobs))
    try:
        for future in [pool.submit(train, cell) for cell in cells]:
            future.result()
    except (KeyboardInterrupt, runner.RunStopped):
        interrupted.set()  # each run's wait stops its training process within half a second
        pool.shutdown(wait=True, cancel_futures=True)
        for cell in cells:
            folder = study.run_folder(args.out.parent, cell)
            if not study.finished(folder, cell.epochs):
                print(f"interrupted: {cell.variant} seed {cell.seed} at epoch {resumes_from(folder)} of {cell.epochs}")
        again = "the same make command" if "MAKELEVEL" in os.environ else "the same command"
        print(f"{again} continues from there: {shlex.join(['python', '-m', 'sb3_conther.compare', *args.command_line])}")
        raise SystemExit(130) from None
    pool.shutdown()


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="UR3Reach-v0")
    parser.add_argument("--variants", nargs="+", default=list(PAPER_VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--algo", default="conther", choices=["conther", "td3"], help="one actor loss for all variants (default: each one's)"
    )
    parser.add_argument("--epochs", type=int, help="default: the paper's (25 reach, 20 trajectory tasks)")
    parser.add_argument("--episodes-per-epoch", type=int, default=50)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="runs in parallel")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--buffer-size", type=int, help="override the YAML's (for tiny budgets)")
    parser.add_argument(
        "--env-kwargs",
        nargs="+",
        metavar="KEY:VALUE",
        help="env settings for every run, as rl_zoo3's --env-kwargs (they replace the YAML's env_kwargs), "
        "e.g. max_joint_acceleration:None for the ideal servo",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/compare"), help="the run folders, the table and the figure")
    parser.add_argument("--hyperparams", type=Path, default=HYPERPARAMS, help="folder of the variants' YAML files")
    parser.add_argument("--progress", action="store_true", help="one run in the foreground with a progress bar")
    parser.add_argument("--last", type=int, default=5, help="epochs averaged in the table")
    parser.add_argument(
        "--export", type=Path, metavar="DIR", help="results folder: DIR/<env>/<variant>/seed_<s>.csv (default <out>/results)"
    )
    parser.add_argument("--no-train", action="store_true", help="start no run: report what the results hold")
    parser.add_argument(
        "--report",
        type=Path,
        metavar="DIR",
        help="train nothing: the table and figure from DIR/<env>/<variant>/seed_<s>.csv alone, written into DIR "
        "(without --epochs, every run cut to the epochs all of them have)",
    )
    parser.add_argument(
        "--stop-when-solved",
        type=int,
        metavar="N",
        help="stop a run once final-step success has been at least --solved-success for N epochs in a row "
        "(default: the full budget)",
    )
    parser.add_argument(
        "--solved-success",
        type=float,
        default=1.0,
        metavar="RATE",
        help="the final-step success that counts towards --stop-when-solved (default 1.0)",
    )
    parser.add_argument(
        "--video",
        type=int,
        metavar="STEPS",
        help="after training, record STEPS steps of each run's final policy as an MP4 (rl_zoo3's record_video, "
        "offscreen) in <out>/videos/<variant>_seed_<s>/",
    )
    args = parser.parse_args(argv)
    args.command_line = list(sys.argv[1:] if argv is None else argv)
    if args.video is not None and args.video < 1:
        parser.error(f"--video needs a number of steps >= 1, got {args.video}")
    results = args.report or args.export or args.out / "results"
    if args.report is not None and args.epochs is None:
        # The epochs every run has: partial runs are cut to them, so that the table compares like with like.
        found = [results / args.env / v / f"seed_{s}.csv" for v in args.variants for s in args.seeds]
        lengths = [len(runner.read_epochs(path).get("epoch", [])) for path in found if path.is_file()]
        args.epochs = min(lengths, default=0) or None
    try:
        study = comparison(args, results)
        cells = study.cells()
    except ValueError as error:
        parser.error(str(error))
    if args.report is not None:
        if not study.group_runs_of(args.env)[0]:
            parser.error(f"no results under {results / args.env} for variants {args.variants} and seeds {args.seeds}")
        path, figure, table, _ = write_report(study, args.report, args.last)
        print(f"{table}\n\nfigure: {figure}\ntable:  {path}")
        return
    if args.progress and len(cells) > 1:
        parser.error("--progress shows one run in the foreground; give one variant and one seed.")
    steps = cells[0].epochs * args.episodes_per_epoch * runner.episode_steps(args.env)
    if len(cells) == 1:
        print(f"1 run of {cells[0].epochs} epochs ({steps:,} steps) on {args.env}")
    else:
        at_once = min(max(1, args.jobs), len(cells))
        print(f"{len(cells)} runs of {cells[0].epochs} epochs ({steps:,} steps each) on {args.env}, {at_once} at a time")
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    if not args.no_train:
        _train(study, cells, args)
    if args.video is not None:
        for cell in cells:
            folder = study.run_folder(args.out.parent, cell)
            if runner.finished(folder, cell.epochs, args.stop_when_solved, args.solved_success):
                videos = args.out / "videos" / f"{cell.variant}_seed_{cell.seed}"
                print(f"video: {study.run(cell, args.threads).record_video(folder, args.video, videos)}", flush=True)
    path, figure, table, curves = write_report(study, args.out, args.last)
    if not curves:
        print(f"no finished runs under {args.out} yet")
        return
    print("\n" + table)
    for name, runs in curves.items():
        per_epoch = np.nanmean(np.stack([run["success_rate"] for run in runner.padded(runs)]), axis=0)
        print(f"{name} success rate per epoch: {' '.join(f'{v:.2f}' for v in per_epoch)}")
    print(f"\nwall time of this command: {time.perf_counter() - start:.0f} s")
    print(f"figure: {figure}\ntable:  {path}")


if __name__ == "__main__":
    main()
