"""
One run of an experiment: the variants, the run folder, rl_zoo3's ``train`` in a child process, its epochs.

Every run, a study's or a comparison's, is ``python -m sb3_conther train`` with ``<hyperparams>/<variant>.yml``
and the paper's epoch protocol (``EpochEvalCallback`` checkpointing into ``<folder>/checkpoints``), in
``<group folder>/<variant>/seed_<s>``. A finished run is kept; a partial one continues from its last epoch
checkpoint in a new rl_zoo3 run folder, with the epochs an uninterrupted run gives.
"""

from __future__ import annotations

import contextlib
import csv
import os
import subprocess
import sys
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import conther_envs  # noqa: F401  (registers the UR3 tasks)


@dataclass(frozen=True)
class Variant:
    """A ``hyperparams/<key>.yml`` file: its label in tables and figures, and the algorithm it trains under."""

    label: str
    algo: str = "conther"


#: Every variant with a YAML file, the paper's five first (in its order), then the baselines and other algorithms.
VARIANTS = {
    "conther_v1": Variant("CONTHER-v1"),
    "conther_v0": Variant("CONTHER-v0"),
    "td3_context": Variant("TD3+Context"),
    "td3_her": Variant("TD3+HER"),
    "td3": Variant("TD3"),
    "sb3_td3_her": Variant("SB3 TD3+HER (MultiInputPolicy)", "td3"),
    "tqc_context": Variant("TQC + context (K=6)", "tqc"),
    "sb3_tqc_her": Variant("TQC+HER (MultiInputPolicy)", "tqc"),
    "sac_context": Variant("SAC + context (K=6)", "sac"),
}
PAPER_VARIANTS = ("conther_v1", "conther_v0", "td3_context", "td3_her", "td3")
#: The paper's protocol (section IV-B/C): epochs per task, of 50 episodes each.
PAPER_EPOCHS = {"UR3Reach-v0": 25, "UR3Sinusoid-v0": 20, "UR3Circle-v0": 20, "UR3Spiral-v0": 20}
#: rl_zoo3's CLI with sb3_conther registered, from any folder (``python -m sb3_conther``, as zoo_plugin.py).
ZOO_LAUNCHER = ("-m", "sb3_conther")
#: The same for a run's training process, which ignores Ctrl-C (SIGINT) from its first instruction: its parent
#: stops it and says where (CPython keeps an inherited SIG_IGN). ``-m`` would import torch and rl_zoo3 first.
TRAIN_LAUNCHER = (
    "-c",
    "import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
    "import runpy; runpy.run_module('sb3_conther', run_name='__main__', alter_sys=True)",
)


def label(variant: str) -> str:
    return VARIANTS[variant].label if variant in VARIANTS else variant


def seeds_label(n: int) -> str:
    """ "1 seed", "3 seeds": the count in a legend."""
    return f"{n} seed{'' if n == 1 else 's'}"


def run_dir(group_folder: Path, variant: str, seed: int) -> Path:
    """A run's folder: ``<group folder>/<variant>/seed_<s>`` (a study's group folder is ``<runs>/<study>/<group>``)."""
    return group_folder / variant / f"seed_{seed}"


def find_epochs(folder: Path) -> Path | None:
    """The newest rl_zoo3 run's ``epochs.csv`` in a run folder (a resumed run has one per start)."""

    def start(path: Path) -> tuple[str, int, str]:  # rl_zoo3 names them <env>_<n>: by n, so that _10 follows _9
        name = path.parent.name
        number = name.rpartition("_")[2]
        return path.parent.parent.name, int(number) if number.isdigit() else -1, name

    found = sorted(folder.glob("*/*/epochs.csv"), key=start)
    return found[-1] if found else None


def read_epochs(path: Path) -> dict[str, np.ndarray]:
    """An ``epochs.csv`` as one array per column (empty for a file with no epoch yet)."""
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    # An empty cell (a column an older version did not write for that epoch) reads as NaN.
    return {key: np.array([float(row[key] or "nan") for row in rows]) for key in rows[0]} if rows else {}


def complete(
    values: dict[str, np.ndarray], epochs: int, stop_when_solved: int | None = None, solved_success: float = 1.0
) -> bool:
    """
    Whether a run's epochs are all there, or it stopped solved: final-step success at least ``solved_success``
    for the last ``stop_when_solved`` epochs.
    """
    if len(values.get("epoch", [])) >= epochs:
        return True
    final = values.get("final_success_rate", np.array([]))
    if stop_when_solved is None or len(final) < stop_when_solved:
        return False
    return bool(np.all(final[-stop_when_solved:] >= solved_success))


def finished(folder: Path, epochs: int, stop_when_solved: int | None = None, solved_success: float = 1.0) -> bool:
    """Whether the run in ``folder`` has its model (a whole zip: SB3 writes it in place) and is :func:`complete`."""
    path = find_epochs(folder)
    if path is None or not any(zipfile.is_zipfile(model) for model in path.parent.glob("*.zip")):
        return False
    return complete(read_epochs(path), epochs, stop_when_solved, solved_success)


def episode_steps(env_id: str) -> int:
    spec = gym.spec(env_id)
    if spec.max_episode_steps is None:
        raise ValueError(f"{env_id} has no max_episode_steps; the epoch protocol needs fixed-length episodes.")
    return int(spec.max_episode_steps)


@dataclass(frozen=True)
class Run:
    """What one training process needs: the run, the protocol, and how it is shown."""

    task: str
    variant: str
    seed: int
    algo: str
    epochs: int
    hyperparams: Path
    episodes_per_epoch: int = 50
    eval_episodes: int = 10
    env_kwargs: tuple[tuple[str, object], ...] = ()
    #: rl_zoo3 ``--hyperparams`` entries, ``key:value``.
    overrides: tuple[str, ...] = ()
    stop_when_solved: int | None = None
    solved_success: float = 1.0
    threads: int = 1
    #: In the foreground, with rl_zoo3's progress bar, instead of into ``train.log``.
    progress: bool = False

    def _zoo(self, command: str, folder: Path, *options: str) -> list[str]:
        """rl_zoo3's ``command`` (with sb3_conther registered) for this run in ``folder``, with its env settings."""
        env_kwargs = ["--env-kwargs", *(f"{key}:{value!r}" for key, value in self.env_kwargs)] if self.env_kwargs else []
        launcher = TRAIN_LAUNCHER if command == "train" else ZOO_LAUNCHER
        zoo = [sys.executable, *launcher, command, "--algo", self.algo, "--env", self.task, "-f", str(folder)]
        return [*zoo, "--seed", str(self.seed), *options, *env_kwargs]

    def zoo_command(self, folder: Path) -> list[str]:
        callback = (
            f"[{{'sb3_conther.EpochEvalCallback': dict(episodes_per_epoch={self.episodes_per_epoch}, "
            f"n_eval_episodes={self.eval_episodes}, checkpoint_dir={str(folder / 'checkpoints')!r}, "
            f"stop_when_solved={self.stop_when_solved}, solved_success={self.solved_success!r})}}]"
        )
        n_timesteps = self.epochs * self.episodes_per_epoch * episode_steps(self.task)
        options = ["-conf", str(self.hyperparams / f"{self.variant}.yml"), "-n", str(n_timesteps)]
        options += ["--num-threads", str(self.threads), "--eval-freq", "-1", *(["--progress"] if self.progress else [])]
        # --verbose 0: the epoch lines of EpochEvalCallback (and the progress bar) instead of SB3's log tables
        return self._zoo("train", folder, *options, "--verbose", "0", "--hyperparams", f"callback:{callback}", *self.overrides)

    def train(self, folder: Path, should_stop: Callable[[], str | None] | None = None) -> str:
        """
        Train (or continue, or keep) the run in ``folder``; say which.

        :param should_stop: Polled twice a second while the run trains: a reason (a string) stops the
            training process and raises ``RunStopped`` (a study worker that lost its claim).
        """
        name = f"{self.variant} seed {self.seed}"
        if finished(folder, self.epochs, self.stop_when_solved, self.solved_success):
            return f"{name}: done before, kept"
        folder.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "OMP_NUM_THREADS": str(self.threads), "MKL_NUM_THREADS": str(self.threads)}
        # The run exits when this process dies (zoo.exit_with_parent): a killed comparison or study
        # worker leaves no run training on its own, so whoever resumes it is the only one writing.
        env["SB3_CONTHER_PARENT_PID"] = str(os.getpid())
        with contextlib.nullcontext() if self.progress else open(folder / "train.log", "a") as log:
            stderr = None if log is None else subprocess.STDOUT
            returncode = _wait(subprocess.Popen(self.zoo_command(folder), env=env, stdout=log, stderr=stderr), should_stop)
        if returncode != 0:
            raise RuntimeError(f"{name} failed (exit {returncode}); see {folder / 'train.log'}")
        # Ended early from outside (rl_zoo3 exits 0)?
        if not finished(folder, self.epochs, self.stop_when_solved, self.solved_success):
            found = find_epochs(folder)
            done = len(read_epochs(found).get("epoch", [])) if found is not None else 0
            return f"{name}: stopped at epoch {done} of {self.epochs}"
        return f"{name}: trained"

    def record_video(self, folder: Path, steps: int, videos: Path) -> Path:
        """Film ``steps`` steps of the final policy into ``videos`` (rl_zoo3's record_video, deterministic, offscreen)."""
        # --no-render: the recorder renders each frame itself; rl_zoo3's extra render() would double the cost.
        command = self._zoo("record_video", folder, "-n", str(steps), "-o", str(videos), "--no-render")
        # MuJoCo needs an offscreen OpenGL without a display (EGL by default; MUJOCO_GL=osmesa also works).
        env = {**os.environ, "OMP_NUM_THREADS": str(self.threads)}
        if not (env.get("DISPLAY") or env.get("WAYLAND_DISPLAY")):
            env.setdefault("MUJOCO_GL", "egl")
        result = subprocess.run(command, env=env, capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(
                f"record_video for {self.variant} seed {self.seed} failed (exit {result.returncode}):\n"
                f"{result.stderr[-2000:]}\nWithout a display MuJoCo renders through EGL; try MUJOCO_GL=osmesa, "
                "or leave out --video."
            )
        found = sorted(videos.glob("*.mp4"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise RuntimeError(f"record_video for {self.variant} seed {self.seed} wrote no .mp4 under {videos}.")
        return found[-1]


class RunStopped(RuntimeError):
    """A training process stopped from outside (``Run.train``'s ``should_stop``): the run was given up, not failed."""


def _wait(process: subprocess.Popen, should_stop: Callable[[], str | None] | None) -> int:
    """
    Wait for ``process``; stop it as soon as ``should_stop`` gives a reason, or when this wait is interrupted.

    Interrupted (Ctrl-C, or a signal turned into KeyboardInterrupt), the process is stopped before the
    interruption goes on, so that whoever continues the run is the only one writing its folder.
    """
    try:
        while should_stop is not None:
            try:
                return process.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                reason = should_stop()
                if reason is not None:
                    raise RunStopped(reason) from None  # stopped below, as on an interruption
        return process.wait()
    except BaseException:
        stop(process)
        raise


def stop(process: subprocess.Popen, grace: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after ``grace`` seconds; return once it has ended."""
    if process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def padded(runs: Sequence[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """Runs of different lengths (one stopped solved) padded with NaN to the longest, epochs numbered 1..n."""
    length = max(len(run["epoch"]) for run in runs)
    out = [{k: np.pad(v, (0, length - len(v)), constant_values=np.nan) for k, v in run.items()} for run in runs]
    for run in out:
        run["epoch"] = np.arange(1, length + 1, dtype=float)
    return out
