"""
Learning check: TQC with the context policy against TQC + HER with MultiInputPolicy, on the paper's epochs.

Both runs take ``hyperparams/tqc_context.yml``'s entry for the task (budget, protocol, TQC settings,
heads); the baseline drops the window (no ContextWindowWrapper) and uses SB3's HerReplayBuffer with
MultiInputPolicy (an MLP of the same heads on the concatenated single-step observation and goal),
with the same relabelling (future, ratio 4). Each (variant, seed) writes ``epochs.csv``
(EpochEvalCallback: success rate per validation transition, final-step success) under ``--out``; the
closing table is the mean over seeds of the last ``--last`` epochs.

    python benchmarks/learning_tqc.py --env UR3Reach-v0 --seeds 0 1 2 --epochs 25 --out runs/tqc_check
    python benchmarks/learning_tqc.py --epochs 1 --episodes-per-epoch 2 --out /tmp/tqc_smoke   # smoke run

Runs one process per (variant, seed), ``--jobs`` at a time, each on one torch thread.
FetchReach-v4 works the same way (``--env FetchReach-v4``) where gymnasium-robotics' Fetch models
load (mujoco < 3.12).
"""

from __future__ import annotations

import argparse
import csv
import os
import pathlib
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import yaml

ROOT = pathlib.Path(__file__).resolve().parents[1]
VARIANTS = {"context": "TQC + ContextTransformerPolicy (K=6)", "her": "TQC + HER, MultiInputPolicy"}


def settings(env_id: str) -> dict[str, Any]:
    """The task's entry of ``hyperparams/tqc_context.yml``, its dict strings evaluated."""
    with open(ROOT / "hyperparams" / "tqc_context.yml") as file:
        entry = dict(yaml.load(file, Loader=yaml.UnsafeLoader)[env_id])
    for key in ("policy_kwargs", "replay_buffer_kwargs"):
        entry[key] = eval(entry.get(key, "dict()"), {"dict": dict})
    return entry


def run(env_id: str, variant: str, seed: int, epochs: int, episodes_per_epoch: int, eval_episodes: int, out: str) -> None:
    """Train one (variant, seed); write ``epochs.csv`` to ``out``."""
    import gymnasium as gym
    import torch as th
    from sb3_contrib import TQC
    from stable_baselines3 import HerReplayBuffer

    import conther_envs  # noqa: F401  (registers the UR3 envs)
    from sb3_conther import ContextHerReplayBuffer, ContextWindowWrapper
    from sb3_conther.callbacks import EpochEvalCallback

    th.set_num_threads(1)
    params = settings(env_id)
    env: gym.Env = gym.make(env_id, **(params.get("env_kwargs") or {}))
    if variant == "context":
        context_len = params["env_wrapper"][0]["sb3_conther.ContextWindowWrapper"]["context_len"]
        env = ContextWindowWrapper(env, context_len)
        policy, buffer_class, policy_kwargs = "ContextTransformerPolicy", ContextHerReplayBuffer, params["policy_kwargs"]
    else:
        net_arch = params["policy_kwargs"].get("net_arch", [256, 256, 256])
        policy, buffer_class, policy_kwargs = "MultiInputPolicy", HerReplayBuffer, {"net_arch": net_arch}
    steps = env.spec.max_episode_steps if env.spec is not None else None
    assert steps is not None, f"{env_id} has no max_episode_steps; the epoch budget is counted in episodes."
    model = TQC(
        policy,
        env,
        learning_rate=params["learning_rate"],
        buffer_size=params["buffer_size"],
        learning_starts=params["learning_starts"],
        batch_size=params["batch_size"],
        tau=params["tau"],
        gamma=params["gamma"],
        train_freq=tuple(params.get("train_freq", (1, "episode"))),  # type: ignore[arg-type]
        gradient_steps=params.get("gradient_steps", 40),
        ent_coef=params.get("ent_coef", "auto"),
        replay_buffer_class=buffer_class,
        replay_buffer_kwargs=params["replay_buffer_kwargs"],
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
    )
    callback = EpochEvalCallback(episodes_per_epoch=episodes_per_epoch, n_eval_episodes=eval_episodes, log_path=out, verbose=0)
    model.learn(epochs * episodes_per_epoch * steps + 1, callback=callback)


def last_epochs(path: pathlib.Path, last: int) -> dict[str, float]:
    with open(path) as file:
        rows = list(csv.DictReader(file))
    tail = rows[-last:]
    return {key: float(np.mean([float(row[key]) for row in tail])) for key in ("success_rate", "final_success_rate")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="UR3Reach-v0")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--epochs", type=int, default=25)
    parser.add_argument("--episodes-per-epoch", type=int, default=50)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--last", type=int, default=3, help="epochs averaged per seed in the table")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default="runs/tqc_learning_check")
    parser.add_argument("--one", nargs=2, metavar=("VARIANT", "SEED"), help=argparse.SUPPRESS)  # a worker process
    args = parser.parse_args()
    out = pathlib.Path(args.out)
    if args.one is not None:
        variant, seed = args.one[0], int(args.one[1])
        folder = out / variant / f"seed_{seed}"
        folder.mkdir(parents=True, exist_ok=True)
        run(args.env, variant, seed, args.epochs, args.episodes_per_epoch, args.eval_episodes, str(folder))
        return

    def worker(job: tuple[str, int]) -> None:
        variant, seed = job
        command = [sys.executable, __file__, *sys.argv[1:], "--one", variant, str(seed)]
        subprocess.run(command, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})

    jobs = [(variant, seed) for seed in args.seeds for variant in VARIANTS]
    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(worker, jobs))
    print(f"{args.env}, seeds {args.seeds}, {args.epochs} epochs of {args.episodes_per_epoch} episodes; last {args.last}:")
    for variant, label in VARIANTS.items():
        per_seed = [last_epochs(out / variant / f"seed_{seed}" / "epochs.csv", args.last) for seed in args.seeds]
        success = [row["success_rate"] for row in per_seed]
        final = [row["final_success_rate"] for row in per_seed]
        print(
            f"  {label:38s} success rate {np.mean(success):.3f} +- {np.std(success):.3f}, "
            f"final-step success {np.mean(final):.3f} +- {np.std(final):.3f}"
        )


if __name__ == "__main__":
    main()
