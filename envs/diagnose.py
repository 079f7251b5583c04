"""How much of the arm's motion the last step alone leaves unknown, per UR3 task and joint-dynamics setting.

    python -m conther_envs.diagnose                     # all four tasks, three settings: docs/diagnose.md's table
    python -m conther_envs.diagnose --tasks UR3Reach-v0 --episodes 60 --out /tmp/diagnose.md

The paper's premise (CONTHER, section II) is that in joint-space control the current state shows the
configuration but not the motion, so the last K steps carry information the current one lacks. Two
measures, for each task and setting:

- **reversal**: a joint moving at -v is asked for +v; the share of the speed error (2v) still left
  after one env step. 0 means the command is reached at once (the last action tells the motion);
  near 1 means the motion lags the command.
- **next TCP displacement, unexplained**: a small MLP (two hidden layers of 128, fitted with Adam on
  random rollouts whose actions are held for 1-8 steps) predicts the next displacement of the tool
  centre point from (last observation, action) and from (the K+1-step window, action); on held-out
  rollouts of the same kind, its mean squared error over the variance of the displacement
  (1 - R^2). The gap between the two columns is what the window adds.

The observation holds no joint velocities (the paper's choice), so what the window adds is motion.
The defaults give docs/diagnose.md's table, in 106 s for its 12 rows on one core of a machine
whose 1024^2 fp32 matmul ran at 73 GFLOP/s on one thread (two training runs on the other).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

import conther_envs
from conther_envs.ur3_env import UR3_JOINT_ACCELERATION, MujocoUR3Env

#: The defaults: the settings of the published table (docs/diagnose.md).
EPISODES, EPOCHS, CONTEXT_LEN = 120, 30, 6

#: Label -> env kwargs of the settings compared by default.
SETTINGS: dict[str, dict[str, Any]] = {
    "ideal servo (0.1.0)": {"max_joint_acceleration": None},
    f"default: {UR3_JOINT_ACCELERATION:g} rad/s^2": {},
    f"{UR3_JOINT_ACCELERATION:g} rad/s^2, delay 2": {"action_delay": 2},
}


def reversal_error_left(env_id: str, settings: dict[str, Any], speed: float = 0.3, seed: int = 0) -> float:
    """
    Share of a reversal's speed error left after one env step, mean over the six joints.

    Every joint is driven at ``-speed`` (share of its action scale) until it has settled, then asked
    for ``+speed`` for one step.
    """
    env = gym.make(env_id, **settings).unwrapped
    assert isinstance(env, MujocoUR3Env)
    env.reset(seed=seed)
    target = speed * env.action_scale
    acceleration = env.max_joint_acceleration
    ramp = 1 if acceleration is None else int(np.ceil(np.max(2 * target) / (acceleration * env.dt)))
    for _ in range(ramp + env.action_delay + 5):  # long enough to settle at -v whatever the setting
        env.step(np.full(6, -speed))
    before = env.data.qvel[env._qvel_adr].copy()
    env.step(np.full(6, speed))
    after = env.data.qvel[env._qvel_adr].copy()
    env.close()
    return float(np.mean((target - after) / (target - before)))


def rollouts(
    env_id: str, settings: dict[str, Any], episodes: int, context_len: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Random rollouts whose actions are held for 1-8 steps.

    :return: last-step features (n, obs + act), window features (n, (K+1) obs + act), next TCP
        displacements (n, 3), and the episode of each row (n,).
    """
    env = gym.make(env_id, **settings)
    rng = np.random.default_rng(seed)
    last, window, displacement, episode = [], [], [], []
    for index in range(episodes):
        obs, _ = env.reset(seed=seed * 100_000 + index)
        history = [obs["observation"]] * (context_len + 1)  # padded by repetition, as ContextWindowWrapper does
        action, hold = np.zeros(6), 0
        done = False
        while not done:
            if hold == 0:
                action, hold = rng.uniform(-1.0, 1.0, 6), int(rng.integers(1, 9))
            hold -= 1
            next_obs, _, terminated, truncated, _ = env.step(action)
            last.append(np.concatenate([history[-1], action]))
            window.append(np.concatenate([*history, action]))
            displacement.append(next_obs["achieved_goal"] - obs["achieved_goal"])
            episode.append(index)
            history = [*history[1:], next_obs["observation"]]
            obs, done = next_obs, terminated or truncated
    env.close()
    return np.array(last), np.array(window), np.array(displacement), np.array(episode)


def unexplained(features: np.ndarray, targets: np.ndarray, train: np.ndarray, epochs: int = 60, seed: int = 0) -> float:
    """Fit a small MLP on the ``train`` rows; held-out mean squared error over the targets' variance."""
    import torch as th  # only the diagnostic needs torch, not the envs

    threads = th.get_num_threads()
    th.set_num_threads(1)  # a model this small gains nothing from more, and others may be training
    try:
        return _fit_and_score(features, targets, train, epochs, seed)
    finally:
        th.set_num_threads(threads)  # the caller's setting, whatever runs after (a test suite, a training)


def _fit_and_score(features: np.ndarray, targets: np.ndarray, train: np.ndarray, epochs: int, seed: int) -> float:
    import torch as th

    th.manual_seed(seed)
    x_mean, x_std = features[train].mean(0), features[train].std(0) + 1e-8
    y_mean, y_std = targets[train].mean(0), targets[train].std(0) + 1e-12
    x = th.as_tensor((features - x_mean) / x_std, dtype=th.float32)
    y = th.as_tensor((targets - y_mean) / y_std, dtype=th.float32)
    train_idx = th.as_tensor(np.flatnonzero(train))
    test_idx = th.as_tensor(np.flatnonzero(~train))
    model = th.nn.Sequential(
        th.nn.Linear(x.shape[1], 128), th.nn.ReLU(), th.nn.Linear(128, 128), th.nn.ReLU(), th.nn.Linear(128, y.shape[1])
    )
    optimizer = th.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-5)
    generator = th.Generator().manual_seed(seed)
    for _ in range(epochs):
        for batch in train_idx[th.randperm(len(train_idx), generator=generator)].split(256):
            loss = (model(x[batch]) - y[batch]).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    with th.no_grad():
        error = (model(x[test_idx]) - y[test_idx]) * th.as_tensor(y_std, dtype=th.float32)
        variance = th.as_tensor(targets[~train].var(0), dtype=th.float32)
    return float(error.pow(2).mean(0).sum() / variance.sum())


def diagnose(
    tasks: Sequence[str],
    settings: dict[str, dict[str, Any]],
    episodes: int = 200,
    context_len: int = 6,
    epochs: int = 60,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """One row per (task, setting): reversal error left, unexplained share from the last step and the window."""
    from tqdm import tqdm  # SB3's progress bar dependency

    rows = []
    pairs = [(env_id, label, kwargs) for env_id in tasks for label, kwargs in settings.items()]
    with tqdm(pairs, desc="diagnose", unit="row", leave=False) as progress:
        for env_id, label, kwargs in progress:
            progress.set_postfix_str(f"{env_id}, {label}")
            last, window, displacement, episode = rollouts(env_id, kwargs, episodes, context_len, seed)
            train = episode < int(0.75 * episodes)  # held-out episodes, not held-out steps of seen episodes
            rows.append(
                {
                    "task": env_id,
                    "setting": label,
                    "reversal_left": reversal_error_left(env_id, kwargs, seed=seed),
                    "last_step": unexplained(last, displacement, train, epochs, seed),
                    "window": unexplained(window, displacement, train, epochs, seed),
                    "samples": len(displacement),
                }
            )
            progress.write(_row(rows[-1], context_len))
    return rows


def _row(row: dict[str, Any], context_len: int) -> str:
    return (
        f"| {row['task']} | {row['setting']} | {row['reversal_left']:.2f} | {row['last_step']:.3f} | "
        f"{row['window']:.3f} | {row['samples']} |"
    )


def table(rows: list[dict[str, Any]], context_len: int) -> str:
    header = (
        "| task | setting | reversal: error left after 1 step | next TCP displacement unexplained, "
        f"last step | same, K+1 = {context_len + 1} step window | samples |\n|---|---|---|---|---|---|"
    )
    return "\n".join([header, *(_row(row, context_len) for row in rows)])


def provenance() -> str:
    """The line under the table: which MuJoCo and torch made it (another MuJoCo release steps the arm a little differently)."""
    import mujoco
    import torch as th

    return f"Computed with mujoco {mujoco.__version__}, torch {th.__version__}, numpy {np.__version__}."


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=[task[0] for task in conther_envs.TASKS])
    parser.add_argument("--episodes", type=int, default=EPISODES, help="random rollouts per task and setting (1/4 held out)")
    parser.add_argument("--context-len", type=int, default=CONTEXT_LEN, help="K: the window holds K+1 steps")
    parser.add_argument("--epochs", type=int, default=EPOCHS, help="passes of the MLP over its training rows")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="also write the table (markdown) to this file")
    args = parser.parse_args(argv)
    if args.episodes < 4:
        parser.error("--episodes must be >= 4 (a quarter of them are held out)")
    print(table([], args.context_len))
    rows = diagnose(args.tasks, SETTINGS, args.episodes, args.context_len, args.epochs, args.seed)
    text = table(rows, args.context_len) + "\n\n" + provenance()
    if args.out:
        with open(args.out, "w") as file:
            file.write(text + "\n")
        print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    main()
