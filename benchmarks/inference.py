"""One control tick of a trained policy: SB3's predict, the streaming controller on torch, and on ONNX Runtime.

    python benchmarks/inference.py                    # 10,000 ticks each, one thread, K=0 and K=6
    python benchmarks/inference.py --ticks 20000

Each arm is timed over the same recorded UR3Reach-v0 observations (random actions, a new episode every
50 steps), one call per tick, on one thread:

- ``predict``: SB3's ``model.predict`` of the window ``ContextWindowWrapper`` built (the wrapper's own
  work is not counted: the windows are built beforehand);
- ``torch``: ``sb3_conther.deploy.controller``, the window built from the raw observation and SB3's
  ``predict`` on it;
- ``onnx``: ``conther_runtime.ContextController.from_onnx``, the window and the exported actor on ONNX
  Runtime (one intra-op thread), with the action scaling.

The model is CONTHER-v1's network (``hyperparams/conther_v1.yml``: [256]*3 heads, the transformer's
defaults, the raw last step), untrained: a tick costs the same whatever the weights. Printed: p50, p99
and max per tick in ms, each arm's p50 and p99 against ``predict``'s measured in the same run, and the
share of the 8 ms (UR CB3, 125 Hz) and 2 ms (e-Series, 500 Hz) budgets. The goal: ONNX Runtime's p99
<= 0.2 ms for K=6 on one core, a tenth of the 500 Hz budget.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import conther_envs  # noqa: F401
from conther_runtime import ContextController, percentiles
from sb3_conther import CONTHER, ContextHerReplayBuffer, ContextWindowWrapper, deploy
from sb3_conther.experiments.provenance import matmul_gflops

BUDGETS_MS = {"125 Hz": 8.0, "500 Hz": 2.0}


class Latest(gym.Wrapper):
    """Keeps the last observation the task itself returned: what a control loop reads, below the window."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        self.obs, info = self.env.reset(**kwargs)
        return self.obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        self.obs, *rest = self.env.step(action)
        return (self.obs, *rest)  # type: ignore[return-value]


def record(k: int, ticks: int, seed: int = 0) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]], list[bool]]:
    """``ticks`` raw observations, the wrapper's windows of them, and whether each starts an episode."""
    raw_env = Latest(gym.make("UR3Reach-v0"))
    env = ContextWindowWrapper(raw_env, context_len=k)
    rng = np.random.default_rng(seed)
    raws: list[dict[str, np.ndarray]] = []
    windows, starts = [], []
    episode = 0
    while len(raws) < ticks:
        window, _ = env.reset(seed=seed + episode)
        for step in range(50):
            raws.append(raw_env.obs)
            windows.append(window)
            starts.append(step == 0)
            window, *_ = env.step(rng.uniform(-1, 1, 6).astype(np.float32))
        episode += 1
    return raws[:ticks], windows[:ticks], starts[:ticks]


def timed(call: Callable[[int], Any], ticks: int, warmup: int = 200) -> np.ndarray:
    for tick in range(warmup):
        call(tick % ticks)
    seconds = np.empty(ticks)
    for tick in range(ticks):
        start = time.perf_counter()
        call(tick)
        seconds[tick] = time.perf_counter() - start
    return seconds


def arms(k: int, ticks: int, folder: Path) -> dict[str, dict[str, float]]:
    """Per arm, the percentiles of one tick over ``ticks`` ticks with a window of K+1 steps."""
    env = ContextWindowWrapper(gym.make("UR3Reach-v0"), context_len=k)
    model = CONTHER(
        "ContextTransformerPolicy",
        env,
        replay_buffer_class=ContextHerReplayBuffer,
        policy_kwargs=dict(concat_last_step=True, net_arch=[256, 256, 256]),
        buffer_size=100,
        device="cpu",
        seed=0,
    )
    path = folder / f"k{k}.zip"
    model.save(path)
    onnx_path, _ = deploy.export(path, folder / f"k{k}.onnx")
    raws, windows, starts = record(k, ticks)
    loaded = deploy.load(path)[0]

    def streaming(control: ContextController) -> Callable[[int], Any]:
        def call(i: int) -> Any:
            if starts[i]:
                control.reset()
            return control.act(raws[i])

        return call

    calls = {
        "predict": lambda i: loaded.predict(windows[i], deterministic=True),
        "torch": streaming(deploy.controller(loaded)),
        "onnx": streaming(ContextController.from_onnx(onnx_path, threads=1)),
    }
    return {name: percentiles(timed(call, ticks)) for name, call in calls.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ticks", type=int, default=10_000)
    parser.add_argument("--contexts", type=int, nargs="+", default=[0, 6])
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"matmul: {matmul_gflops():.0f} GFLOP/s (one thread, 1024x1024 float32)")
    lines = [
        f"{'K':>2} {'arm':<8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'p50/predict':>12} {'p99/predict':>12}"
        + "".join(f" {'p99/' + name:>11}" for name in BUDGETS_MS)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for k in args.contexts:
            found = arms(k, args.ticks, Path(tmp))
            base = found["predict"]
            for name, p in found.items():
                line = f"{k:>2} {name:<8} {p['p50']:>8.3f} {p['p99']:>8.3f} {p['max']:>8.3f}"
                line += f" {p['p50'] / base['p50']:>12.2f} {p['p99'] / base['p99']:>12.2f}"
                line += "".join(f" {p['p99'] / budget:>11.1%}" for budget in BUDGETS_MS.values())
                lines.append(line)
    print(f"{args.ticks:,} ticks per arm, one thread (torch and ONNX Runtime)")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
