"""
Time per gradient step: CONTHER-v1 (ContextTransformerPolicy) against TD3 with an MLP, on the same data,
and both against the arithmetic floor of the machine; with ``--algos sac tqc``, SAC's and TQC's context
steps against their own MultiInputPolicy (MLP) steps, side by side in the same run.

Both models train from a replay buffer holding the same random windowed observations (UR3 reach
sizes: observation 63, goal 3, action 6, K=6), so the figures measure the update alone: sampling,
target computation, the critic step and, every ``policy_delay`` steps, the actor and target updates.
Rounds alternate between the models and a 2048 x 2048 fp32 matmul at the same thread count; the
median of each is reported.

The floor of a model's step is its matmul FLOPs per gradient step, counted by torch
(``FlopCounterMode`` around ``train`` over one ``policy_delay`` cycle: ``policy_delay`` critic updates
and one actor update, divided by ``policy_delay``), divided by the measured matmul throughput. It
leaves out everything that is not a matmul (elementwise work, sampling, Adam), so a step cannot reach
it; the distance to it is the overhead left.

    python benchmarks/update.py            # defaults: batch 256, 2 threads
    python benchmarks/update.py --threads 1
    python benchmarks/update.py --d-model 128 --n-layers 2
    python benchmarks/update.py --algos td3 sac tqc   # "x base": each context step over its algorithm's MLP step
    python benchmarks/update.py --algos sac tqc --compare-encoder-backward   # and the actor loss as before 0.3.0
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import TQC
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.logger import configure
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from torch.utils.flop_counter import FlopCounterMode

import sb3_conther  # noqa: F401  (registers "ContextTransformerPolicy" for SAC and TQC)
from sb3_conther.conther import CONTHER


class WindowedSpacesEnv(gym.Env):
    """Spaces only: the shapes of ``ContextWindowWrapper(UR3Reach, context_len)``; never stepped."""

    def __init__(self, context_len: int, obs_dim: int, goal_dim: int, action_dim: int) -> None:
        window = context_len + 1
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(-np.inf, np.inf, (window, obs_dim), np.float32),
                "achieved_goal": spaces.Box(-np.inf, np.inf, (goal_dim,), np.float32),
                "desired_goal": spaces.Box(-np.inf, np.inf, (window, goal_dim), np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        return self.observation_space.sample(), -1.0, False, False, {}


def fill(buffer: DictReplayBuffer, seed: int) -> None:
    """Fill ``buffer`` completely with reproducible random transitions (same seed, same data)."""
    rng = np.random.default_rng(seed)
    for store in (buffer.observations, buffer.next_observations):
        for key, array in store.items():
            store[key] = rng.standard_normal(array.shape).astype(array.dtype)
    buffer.actions = rng.uniform(-1, 1, buffer.actions.shape).astype(buffer.actions.dtype)
    buffer.rewards = -(rng.random(buffer.rewards.shape) < 0.9).astype(np.float32)
    buffer.dones = np.zeros_like(buffer.dones)
    buffer.full = True


def time_per_step(model: OffPolicyAlgorithm, steps: int, batch_size: int) -> float:
    """Seconds per gradient step over ``steps`` steps of ``model.train``."""
    synchronize(model.device)
    start = time.perf_counter()
    model.train(gradient_steps=steps, batch_size=batch_size)
    synchronize(model.device)  # a GPU runs the queued kernels after train() returns
    return (time.perf_counter() - start) / steps


def synchronize(device: th.device | str) -> None:
    if th.device(device).type == "cuda":
        th.cuda.synchronize(device)


def flops_per_step(model: OffPolicyAlgorithm, batch_size: int) -> float:
    """
    Matmul FLOPs per gradient step, counted by torch over one ``policy_delay`` cycle of ``model.train``.

    :param model: A TD3-family model (``policy_delay`` attribute).
    :param batch_size: Minibatch size.
    :return: FLOPs of the cycle (``policy_delay`` critic updates, one actor update) over ``policy_delay``.
    """
    delay = int(getattr(model, "policy_delay", 1))
    with FlopCounterMode(display=False) as counter:
        model.train(gradient_steps=delay, batch_size=batch_size)
    return counter.get_total_flops() / delay


def matmul_throughput(size: int = 2048, repeats: int = 2, device: str = "cpu") -> float:
    """FLOP/s of ``repeats`` fp32 ``size`` x ``size`` matmuls on ``device`` (a CPU: at the current thread count), best one."""
    a, b = th.randn(size, size, device=device), th.randn(size, size, device=device)
    out = th.empty(size, size, device=device)
    th.mm(a, b, out=out)  # warm-up: the library's first call sets up its buffers
    best = float("inf")
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        th.mm(a, b, out=out)
        synchronize(device)
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--context-len", type=int, default=6)
    parser.add_argument("--obs-dim", type=int, default=63, help="UR3: the robot's state, without the goal")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=100, help="gradient steps per timed round")
    parser.add_argument("--rounds", type=int, default=5, help="timed rounds per model, alternating")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--device", default="cpu", help="SB3's device for every model, e.g. cuda (the matmul figure is then the GPU's)"
    )
    parser.add_argument("--d-model", type=int, default=None, help="override the policy default")
    parser.add_argument("--n-heads", type=int, default=None)
    parser.add_argument("--n-layers", type=int, default=None)
    parser.add_argument("--ff-dim", type=int, default=None)
    parser.add_argument("--gated", action="store_true")
    parser.add_argument(
        "--compare-encoder-backward",
        action="store_true",
        help="also time SAC/TQC context with the actor loss's backward through the critics' encoders (as before 0.3.0)",
    )
    parser.add_argument(
        "--algos",
        nargs="+",
        choices=("td3", "sac", "tqc"),
        default=["td3"],
        help="td3: TD3 MLP and CONTHER-v1; sac, tqc: the algorithm with MultiInputPolicy and with the context policy",
    )
    args = parser.parse_args()

    th.set_num_threads(args.threads)
    env = WindowedSpacesEnv(args.context_len, obs_dim=args.obs_dim, goal_dim=3, action_dim=6)
    overrides = {"d_model": args.d_model, "n_heads": args.n_heads, "n_layers": args.n_layers, "ff_dim": args.ff_dim}
    policy_kwargs: dict[str, Any] = {key: value for key, value in overrides.items() if value is not None}
    if args.gated:
        policy_kwargs["gated"] = True
    common: dict[str, Any] = dict(buffer_size=20_000, replay_buffer_class=DictReplayBuffer, seed=0, device=args.device)
    mlp = {"net_arch": [256, 256, 256]}  # the context policies' head default
    models: dict[str, OffPolicyAlgorithm] = {}
    #: Each model's baseline: its algorithm with MultiInputPolicy (the "x base" column).
    base: dict[str, str] = {}
    if "td3" in args.algos:
        td3_name, conther_name = "TD3 MultiInputPolicy [256,256,256]", "CONTHER-v1 ContextTransformerPolicy"
        models[td3_name] = TD3("MultiInputPolicy", env, policy_kwargs=mlp, **common)
        models[conther_name] = CONTHER("ContextTransformerPolicy", env, policy_kwargs=policy_kwargs, **common)
        base.update({td3_name: td3_name, conther_name: td3_name})
    for algo, algo_class in (("sac", SAC), ("tqc", TQC)):
        if algo in args.algos:
            mlp_name, context_name = (
                f"{algo.upper()} MultiInputPolicy [256,256,256]",
                f"{algo.upper()} ContextTransformerPolicy",
            )
            models[mlp_name] = algo_class("MultiInputPolicy", env, policy_kwargs=mlp, **common)
            models[context_name] = algo_class("ContextTransformerPolicy", env, policy_kwargs=policy_kwargs, **common)
            base.update({mlp_name: mlp_name, context_name: mlp_name})
            if args.compare_encoder_backward:
                backward_name = f"{algo.upper()} context, encoder backward"
                models[backward_name] = algo_class("ContextTransformerPolicy", env, policy_kwargs=policy_kwargs, **common)
                models[backward_name].policy.critic.detach_encoders_for_actor = False  # type: ignore[union-attr]
                base[backward_name] = mlp_name
    flops: dict[str, float] = {}
    for name, model in models.items():
        assert isinstance(model.replay_buffer, DictReplayBuffer)
        fill(model.replay_buffer, seed=1)
        model.set_logger(configure(None, []))
        model.train(gradient_steps=20, batch_size=args.batch_size)  # warm-up
        flops[name] = flops_per_step(model, args.batch_size)

    times: dict[str, list[float]] = {name: [] for name in models}
    throughputs: list[float] = []
    for _ in range(args.rounds):
        for name, model in models.items():
            times[name].append(time_per_step(model, args.steps, args.batch_size))
        throughputs.append(matmul_throughput(device=args.device))

    settings = next(model.policy.settings for model in models.values() if hasattr(model.policy, "settings"))
    sizes = {key: getattr(settings, key) for key in ("d_model", "n_heads", "n_layers", "ff_dim")}
    where = th.cuda.get_device_name(args.device) if args.device.startswith("cuda") else f"{th.get_num_threads()} CPU threads"
    print(f"torch {th.__version__}, {where}, batch {args.batch_size}, K={args.context_len}, {sizes}")
    throughput = float(np.median(throughputs))
    rounds = ", ".join(f"{t / 1e9:.1f}" for t in throughputs)
    print(f"matmul 2048x2048 fp32: median {throughput / 1e9:.1f} GFLOP/s ({rounds})")
    # Median and best round: the best is the figure least disturbed by other processes on the machine.
    medians = {name: float(np.median(values)) for name, values in times.items()}
    columns = ("ms/step", 8), ("best", 7), ("GFLOP", 6), ("floor", 6), ("x floor", 7), ("x base", 6)
    print(f"{'':37s} " + " ".join(f"{title:>{width}s}" for title, width in columns) + "  rounds (ms), params")
    for name, median in medians.items():
        params = sum(p.numel() for p in models[name].policy.parameters())
        rounds = ", ".join(f"{1e3 * t:.2f}" for t in times[name])
        floor = flops[name] / throughput
        print(
            f"{name:37s} {1e3 * median:8.2f} {1e3 * min(times[name]):7.2f} {flops[name] / 1e9:6.3f} {1e3 * floor:6.2f} "
            f"{median / floor:6.2f}x {median / medians[base[name]]:5.2f}x  ({rounds}), {params}"
        )
    print(
        "floor: matmul FLOPs per step (torch's count, mean over a policy_delay cycle) / the matmul throughput; "
        "x floor and x base: median step over the floor and over the median step of the same algorithm with "
        "MultiInputPolicy (an MLP on the flattened window)"
    )


if __name__ == "__main__":
    main()
