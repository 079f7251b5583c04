"""The paper's comparison as one command: five variants x seeds, through RL Zoo, then panels and a table.

    python -m sb3_conther.compare --env UR3Reach-v0 --seeds 0 1 2            # all five variants
    python -m sb3_conther.compare --env UR3Reach-v0 --variants conther_v1 --seeds 0 --progress

Each run is rl_zoo3's ``train`` (``python -m sb3_conther train``) with ``hyperparams/<variant>.yml``
in ``<out>/<variant>/seed_<s>``,
as many in parallel as ``--jobs`` (default: the number of cores), each on one torch thread. A run
that finished (its ``epochs.csv`` has every epoch, or it stopped solved, and its model is saved) is
kept; a partial one continues from its last epoch checkpoint (``<run>/checkpoints``), so an
interrupted comparison, killed at any point, resumes where it stopped and gives the epochs an
uninterrupted one would have. Then it draws the paper's panels
(actor loss, critic loss, mean reward, success rate against epoch; mean and spread over seeds) in
``<out>/<env>_comparison.png`` and writes ``<out>/<env>_summary.csv``/``.md``: last-5-epoch averages
and CONTHER-v1's improvement, in percentage points of success rate, over the mean of the others
and over each one (the paper reports +38.46 over the mean and +28.21 over TD3+HER).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from sb3_conther.data import HYPERPARAMS

#: hyperparams/<key>.yml -> label in plots and tables, in the paper's order.
VARIANTS = {
    "conther_v1": "CONTHER-v1",
    "conther_v0": "CONTHER-v0",
    "td3_context": "TD3+Context",
    "td3_her": "TD3+HER",
    "td3": "TD3",
}
PANELS = (
    ("actor_loss", "Actor loss"),
    ("critic_loss", "Critic loss"),
    ("mean_reward", "Mean reward"),
    ("success_rate", "Success rate"),
)
#: The paper's protocol (section IV-B/C): epochs per task, 50 episodes an epoch, 10 validation episodes.
PAPER_EPOCHS = {"UR3Reach-v0": 25, "UR3Sinusoid-v0": 20, "UR3Circle-v0": 20, "UR3Spiral-v0": 20}
#: rl_zoo3's CLI with sb3_conther registered, from any folder (``python -m sb3_conther``, as zoo_plugin.py).
ZOO_LAUNCHER = ("-m", "sb3_conther")


def run_dir(out: Path, variant: str, seed: int) -> Path:
    return out / variant / f"seed_{seed}"


def find_epochs(folder: Path) -> Path | None:
    found = sorted(folder.glob("*/*/epochs.csv"))
    return found[-1] if found else None


def read_epochs(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    if not rows:
        return {}
    return {key: np.array([float(row[key]) for row in rows]) for key in rows[0]}


def finished(folder: Path, epochs: int, stop_when_solved: int | None = None) -> bool:
    """Whether the run in ``folder`` has its model and every epoch (or stopped solved, with that rule)."""
    path = find_epochs(folder)
    if path is None or not list(path.parent.glob("*.zip")):
        return False
    log = read_epochs(path)
    if len(log.get("epoch", [])) >= epochs:
        return True
    final = log.get("final_success_rate", np.array([]))
    return stop_when_solved is not None and len(final) >= stop_when_solved and bool(np.all(final[-stop_when_solved:] == 1.0))


def zoo_command(args: argparse.Namespace, variant: str, seed: int, folder: Path, n_timesteps: int) -> list[str]:
    callback = (
        f"[{{'sb3_conther.protocol.callbacks.EpochEvalCallback': dict(episodes_per_epoch={args.episodes_per_epoch}, "
        f"n_eval_episodes={args.eval_episodes}, checkpoint_dir={str(folder / 'checkpoints')!r}, "
        f"stop_when_solved={args.stop_when_solved})}}]"
    )
    command = [
        sys.executable,
        *ZOO_LAUNCHER,
        "train",
        "--algo",
        args.algo,
        "--env",
        args.env,
        "-conf",
        str(args.hyperparams / f"{variant}.yml"),
        "-f",
        str(folder),
        "--seed",
        str(seed),
        "-n",
        str(n_timesteps),
        "--num-threads",
        str(args.threads),
        "--eval-freq",
        "-1",
        "--verbose",
        "0",  # the epoch lines of EpochEvalCallback (and the progress bar) instead of SB3's log tables
        "--hyperparams",
        f"callback:{callback}",
        *([f"buffer_size:{args.buffer_size}"] if args.buffer_size else []),
        *getattr(args, "extra_hyperparams", []),  # a study's overrides (sb3_conther.study), key:value
    ]
    if args.env_kwargs:
        command += ["--env-kwargs", *args.env_kwargs]
    if args.progress:
        command.append("--progress")
    return command


def video_command(args: argparse.Namespace, variant: str, seed: int, folder: Path) -> list[str]:
    """rl_zoo3's own record_video, through the plugin, on the run's final model: ``args.video`` steps, offscreen."""
    command = [sys.executable, *ZOO_LAUNCHER, "record_video", "--algo", args.algo, "--env", args.env, "-f", str(folder)]
    # --no-render: the recorder renders each frame itself; rl_zoo3's extra render() would double the cost.
    command += ["-n", str(args.video), "--seed", str(seed), "-o", str(video_dir(args.out, variant, seed)), "--no-render"]
    if args.env_kwargs:
        command += ["--env-kwargs", *args.env_kwargs]
    return command


def video_dir(out: Path, variant: str, seed: int) -> Path:
    return out / "videos" / f"{variant}_seed_{seed}"


def record_video(args: argparse.Namespace, variant: str, seed: int) -> Path:
    """Write an MP4 of the trained policy (``args.video`` steps, deterministic) and return its path."""
    folder = run_dir(args.out, variant, seed)
    # MuJoCo needs an offscreen OpenGL without a display (EGL by default; MUJOCO_GL=osmesa also works).
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    if not (env.get("DISPLAY") or env.get("WAYLAND_DISPLAY")):
        env.setdefault("MUJOCO_GL", "egl")
    result = subprocess.run(video_command(args, variant, seed, folder), env=env, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(
            f"record_video for {variant} seed {seed} failed (exit {result.returncode}):\n{result.stderr[-2000:]}\n"
            "Without a display MuJoCo renders through EGL; try MUJOCO_GL=osmesa, or leave out --video."
        )
    videos = sorted(video_dir(args.out, variant, seed).glob("*.mp4"), key=lambda p: p.stat().st_mtime)
    if not videos:
        raise RuntimeError(f"record_video for {variant} seed {seed} wrote no .mp4 under {video_dir(args.out, variant, seed)}.")
    return videos[-1]


class RunStopped(RuntimeError):
    """A training process stopped from outside (``run_one``'s ``should_stop``): the run was given up, not failed."""


def _wait(process: subprocess.Popen, should_stop: Callable[[], str | None] | None) -> int:
    """Wait for ``process``; stop it (SIGTERM, then SIGKILL after 5 s) as soon as ``should_stop`` gives a reason."""
    while should_stop is not None:
        try:
            return process.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            reason = should_stop()
            if reason is not None:
                process.terminate()
                try:
                    process.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
                raise RunStopped(reason) from None
    return process.wait()


def run_one(
    args: argparse.Namespace,
    variant: str,
    seed: int,
    n_timesteps: int,
    epochs: int,
    should_stop: Callable[[], str | None] | None = None,
) -> str:
    """
    Train (or continue, or keep) one run through rl_zoo3's ``train``; say which.

    :param should_stop: Polled twice a second while the run trains: a reason (a string) stops the
        training process and raises ``RunStopped`` (a study worker that lost its claim).
    """
    folder = run_dir(args.out, variant, seed)
    if finished(folder, epochs, args.stop_when_solved):
        return f"{variant} seed {seed}: done before, kept"
    # A partial run continues from folder/checkpoints (EpochEvalCallback), in a new zoo run folder.
    folder.mkdir(parents=True, exist_ok=True)
    command = zoo_command(args, variant, seed, folder, n_timesteps)
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    # The run exits when this process dies (zoo.exit_with_parent): a killed comparison or
    # study worker leaves no run training on its own, so whoever resumes it is the only one writing.
    env["SB3_CONTHER_PARENT_PID"] = str(os.getpid())
    if args.progress:  # one run in the foreground: its progress bar and epoch lines go to the terminal
        returncode = _wait(subprocess.Popen(command, env=env), should_stop)
    else:
        with open(folder / "train.log", "a") as log:
            returncode = _wait(subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT), should_stop)
    if returncode != 0:
        raise RuntimeError(f"{variant} seed {seed} failed (exit {returncode}); see {folder / 'train.log'}")
    return f"{variant} seed {seed}: trained"


def collect(
    out: Path, variants: Sequence[str], seeds: Sequence[int], epochs: int, stop_when_solved: int | None = None
) -> dict[str, dict[str, np.ndarray]]:
    """
    Per variant and metric, an array (seeds, epochs) of the runs that finished.

    A run that stopped solved (``stop_when_solved``) is padded with NaN after its last epoch.
    """
    data: dict[str, dict[str, np.ndarray]] = {}
    for variant in variants:
        runs = []
        for seed in seeds:
            folder = run_dir(out, variant, seed)
            path = find_epochs(folder)
            if path is not None and finished(folder, epochs, stop_when_solved):
                values = read_epochs(path)
                runs.append({key: value[:epochs] for key, value in values.items()})
        if runs:
            length = max(len(run["epoch"]) for run in runs)
            padded = [{k: np.pad(v, (0, length - len(v)), constant_values=np.nan) for k, v in run.items()} for run in runs]
            for run in padded:
                run["epoch"] = np.arange(1, length + 1, dtype=float)
            data[variant] = {key: np.stack([run[key] for run in padded]) for key in padded[0]}
    return data


def export_results(out: Path, dest: Path, variants: Sequence[str], seeds: Sequence[int]) -> list[Path]:
    """Copy each run's ``epochs.csv`` (finished or not) to ``dest/<variant>/seed_<s>.csv``, the committed layout."""
    written = []
    for variant in variants:
        for seed in seeds:
            path = find_epochs(run_dir(out, variant, seed))
            if path is not None and read_epochs(path):
                target = dest / variant / f"seed_{seed}.csv"
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(path.read_text())
                written.append(target)
    return written


def collect_results(
    results: Path, variants: Sequence[str], seeds: Sequence[int]
) -> tuple[dict[str, dict[str, np.ndarray]], int]:
    """
    Per variant and metric, an array (seeds, epochs) from ``results/<variant>/seed_<s>.csv``, partial runs included.

    Every run is cut to the epochs that all of them have, so that a table compares like with like.

    :return: The data and that number of epochs.
    """
    runs = {
        (variant, seed): read_epochs(results / variant / f"seed_{seed}.csv")
        for variant in variants
        for seed in seeds
        if (results / variant / f"seed_{seed}.csv").is_file()
    }
    runs = {key: values for key, values in runs.items() if values}
    if not runs:
        return {}, 0
    common = min(len(values["epoch"]) for values in runs.values())
    data: dict[str, dict[str, np.ndarray]] = {}
    for variant in variants:
        mine = [values for (v, _), values in runs.items() if v == variant]
        if mine:
            data[variant] = {key: np.stack([run[key][:common] for run in mine]) for key in mine[0]}
    return data, common


def summarize(data: dict[str, dict[str, np.ndarray]], last: int = 5) -> list[dict[str, float | str]]:
    """Last-``last``-epoch averages per variant, and CONTHER-v1's gain over each other variant."""
    rows: list[dict[str, float | str]] = []
    for variant, metrics in data.items():
        row: dict[str, float | str] = {"variant": VARIANTS.get(variant, variant), "seeds": float(len(metrics["epoch"]))}
        for key, _ in (*PANELS, ("final_success_rate", "")):
            tail = metrics[key][:, -last:]
            row[key] = float(np.nanmean(tail))
            row[f"{key}_std"] = float(np.nanstd(np.nanmean(tail, axis=1)))
        rows.append(row)
    if "conther_v1" in data:
        best = next(r for r in rows if r["variant"] == VARIANTS["conther_v1"])
        others = [r for r in rows if r is not best]
        for r in rows:
            r["v1_gain_pp"] = 100 * (float(best["success_rate"]) - float(r["success_rate"])) if r is not best else 0.0
        if others:
            mean_others = float(np.mean([float(r["success_rate"]) for r in others]))
            best["v1_gain_over_mean_pp"] = 100 * (float(best["success_rate"]) - mean_others)
    return rows


def write_table(rows: list[dict[str, float | str]], out: Path, env_id: str, last: int, epochs: int | None = None) -> Path:
    keys = sorted({key for row in rows for key in row}, key=lambda k: (k != "variant", k))
    with open(out / f"{env_id}_summary.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    of = f" of the first {epochs} (every run has them)" if epochs is not None else ""
    lines = [
        f"Last {last} epochs{of} on {env_id} (mean over seeds, +- std of the per-seed means)",
        "",
        "| variant | seeds | success rate | final-step success | mean reward | CONTHER-v1 gain (pp) |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['variant']} | {int(float(row['seeds']))} | {float(row['success_rate']):.3f} +- "
            f"{float(row['success_rate_std']):.3f} | {float(row['final_success_rate']):.3f} | "
            f"{float(row['mean_reward']):+.3f} | {float(row.get('v1_gain_pp', float('nan'))):+.1f} |"
        )
    gain = next((row.get("v1_gain_over_mean_pp") for row in rows if "v1_gain_over_mean_pp" in row), None)
    if gain is not None:
        lines += ["", f"CONTHER-v1 over the mean of the other variants: {float(gain):+.1f} pp (paper: +38.46)"]
    path = out / f"{env_id}_summary.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def seeds_label(n: int) -> str:
    """ "1 seed", "3 seeds": the count in a legend."""
    return f"{n} seed{'' if n == 1 else 's'}"


def plot(data: dict[str, dict[str, np.ndarray]], out: Path, env_id: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.4))
    for ax, (key, title) in zip(axes, PANELS, strict=True):
        for variant, metrics in data.items():
            epochs = metrics["epoch"][0]
            mean, std = np.nanmean(metrics[key], axis=0), np.nanstd(metrics[key], axis=0)
            n_seeds = metrics[key].shape[0]
            (line,) = ax.plot(epochs, mean, label=f"{VARIANTS.get(variant, variant)} ({seeds_label(n_seeds)})")
            ax.fill_between(epochs, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    axes[-1].set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{env_id}: mean and spread (std) over seeds")
    fig.tight_layout()
    path = out / f"{env_id}_comparison.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def episode_steps(env_id: str) -> int:
    import gymnasium as gym

    import conther_envs  # noqa: F401

    spec = gym.spec(env_id)
    if spec.max_episode_steps is None:
        raise ValueError(f"{env_id} has no max_episode_steps; the epoch protocol needs fixed-length episodes.")
    return int(spec.max_episode_steps)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="UR3Reach-v0")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--algo", default="conther", choices=["conther", "td3"], help="one actor loss for all variants")
    parser.add_argument("--epochs", type=int, default=None, help="default: the paper's (25 reach, 20 trajectory tasks)")
    parser.add_argument("--episodes-per-epoch", type=int, default=50)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="runs in parallel")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--buffer-size", type=int, default=None, help="override the YAML's (for tiny budgets)")
    parser.add_argument(
        "--env-kwargs",
        nargs="+",
        default=None,
        metavar="KEY:VALUE",
        help="env settings for every run, as rl_zoo3's --env-kwargs (they replace the YAML's env_kwargs), "
        "e.g. max_joint_acceleration:None for the ideal servo",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/compare"))
    parser.add_argument("--hyperparams", type=Path, default=HYPERPARAMS, help="folder of the variants' YAML files")
    parser.add_argument("--progress", action="store_true", help="one run in the foreground with a progress bar")
    parser.add_argument("--last", type=int, default=5, help="epochs averaged in the table")
    parser.add_argument(
        "--export", type=Path, default=None, metavar="DIR", help="copy every run's epochs.csv to DIR/<variant>/seed_<s>.csv"
    )
    parser.add_argument("--no-train", action="store_true", help="start no run: export and summarise what --out holds")
    parser.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="DIR",
        help="train nothing: the table and figure from DIR/<variant>/seed_<s>.csv alone (partial runs cut to "
        "the epochs all runs have), written into DIR",
    )
    parser.add_argument(
        "--stop-when-solved",
        type=int,
        default=None,
        metavar="N",
        help="stop a run once final-step success has been 1.0 for N epochs in a row (default: the full budget)",
    )
    parser.add_argument(
        "--video",
        type=int,
        default=None,
        metavar="STEPS",
        help="after training, record STEPS steps of each run's final policy as an MP4 (rl_zoo3's record_video, "
        "offscreen) in <out>/videos/<variant>_seed_<s>/",
    )
    args = parser.parse_args(argv)
    if args.video is not None and args.video < 1:
        parser.error(f"--video needs a number of steps >= 1, got {args.video}")
    if args.report is not None:
        data, common = collect_results(args.report, args.variants, args.seeds)
        if not data:
            parser.error(f"no results under {args.report} for variants {args.variants} and seeds {args.seeds}")
        rows = summarize(data, args.last)
        table = write_table(rows, args.report, args.env, args.last, epochs=common)
        figure = plot(data, args.report, args.env)
        print(table.read_text() + f"\nfigure: {figure}\ntable:  {table}")
        return
    epochs = args.epochs or PAPER_EPOCHS.get(args.env, 20)
    n_timesteps = epochs * args.episodes_per_epoch * episode_steps(args.env)
    args.out.mkdir(parents=True, exist_ok=True)
    runs = [(variant, seed) for variant in args.variants for seed in args.seeds]
    if args.progress and len(runs) > 1:
        parser.error("--progress shows one run in the foreground; give one variant and one seed.")
    print(f"{len(runs)} runs of {epochs} epochs ({n_timesteps:,} steps each) on {args.env}, {args.jobs} at a time")
    start = time.perf_counter()
    if not args.no_train:
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            for message in pool.map(lambda run: run_one(args, run[0], run[1], n_timesteps, epochs), runs):
                print(message, flush=True)
    if args.video is not None:
        for variant, seed in runs:
            if finished(run_dir(args.out, variant, seed), epochs, args.stop_when_solved):
                print(f"video: {record_video(args, variant, seed)}", flush=True)
    if args.export is not None:
        for path in export_results(args.out, args.export, args.variants, args.seeds):
            print(f"exported {path}")
    data = collect(args.out, args.variants, args.seeds, epochs, args.stop_when_solved)
    if not data:
        print(f"no finished runs under {args.out} yet; --export copies the partial ones' epochs")
        return
    rows = summarize(data, args.last)
    table = write_table(rows, args.out, args.env, args.last)
    figure = plot(data, args.out, args.env)
    print("\n" + table.read_text())
    for variant, metrics in data.items():
        per_epoch = " ".join(f"{v:.2f}" for v in np.nanmean(metrics["success_rate"], axis=0))
        print(f"{VARIANTS[variant]} success rate per epoch: {per_epoch}")
    print(f"\nwall time of this command: {time.perf_counter() - start:.0f} s")
    print(f"figure: {figure}\ntable:  {table}")


if __name__ == "__main__":
    main()
