"""
Fingerprints of trained models: what a refactor must leave bit for bit the same.

Each case builds a seeded model on a UR3 task, trains it briefly (real env steps, real gradient
steps), and records a hash of every parameter and the exact deterministic actions and critic values
on a fixed batch of observations. ``tests/data/fingerprints_0.3.0.json`` holds those of sb3_conther
0.3.0, one record a machine, each written by 0.3.0's code on that machine::

    python -m tests.fingerprints --write tests/data/fingerprints_0.3.0.json --code "sb3_conther 0.3.0 (5afc89c)"

Float results depend on more than torch's CPU capability (:mod:`tests.machine`): each record carries
its machine's whole identity, and bit-for-bit comparisons are made only on a machine with the same one.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from sb3_contrib import TQC
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise

import conther_envs  # noqa: F401  (registers the UR3 tasks)
from sb3_conther import CONTHER, ContextHerReplayBuffer, ContextWindowWrapper
from tests import machine

SMALL = dict(d_model=16, n_heads=2, n_layers=1, ff_dim=32, net_arch=[32, 32, 32])
TRAIN: dict[str, Any] = dict(
    learning_starts=100,
    batch_size=32,
    buffer_size=5_000,
    train_freq=(1, "episode"),
    gradient_steps=10,
    seed=0,
    device="cpu",
    replay_buffer_class=ContextHerReplayBuffer,
)
STEPS = 300
#: Every other setting of 0.3.0's CONTHER, named: a change of CONTHER's defaults cannot move the fingerprints.
CONTHER_0_3_0: dict[str, Any] = dict(
    learning_rate=1e-3,
    gamma=0.99,
    tau=0.05,
    policy_delay=2,
    target_policy_noise=0.2,
    target_noise_clip=0.5,
    action_l2=1.0,
    actor_q="min",
    target_update="episode",
    exploration_noise=0.0,  # each case gives its action_noise
)
#: The same for SB3's TD3 (its defaults, which the fingerprints were recorded with).
TD3_2_9: dict[str, Any] = dict(
    learning_rate=1e-3, gamma=0.99, tau=0.005, policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5
)


def _env(task: str, context_len: int | None) -> gym.Env:
    env = gym.make(task)
    return env if context_len is None else ContextWindowWrapper(env, context_len)


def small(**extra: Any) -> dict[str, Any]:
    """A new dict every time: SB3's SAC and TQC write ``use_sde`` into the policy_kwargs they are given."""
    return {**SMALL, **extra}


def _noise() -> NormalActionNoise:
    return NormalActionNoise(np.zeros(6), 0.2 * np.ones(6))


#: name -> how to build the model (every one trains STEPS env steps).
CASES: dict[str, Callable[[], Any]] = {
    "conther_v1_reach_k3": lambda: CONTHER(
        "ContextTransformerPolicy",
        _env("UR3Reach-v0", 3),
        policy_kwargs=small(),
        action_noise=_noise(),
        **TRAIN,
        **CONTHER_0_3_0,
    ),
    "conther_v0_reach_k3": lambda: CONTHER(
        "ContextTransformerPolicy",
        _env("UR3Reach-v0", 3),
        policy_kwargs=small(concat_last_step=False),
        action_noise=_noise(),
        **TRAIN,
        **CONTHER_0_3_0,
    ),
    "conther_window_of_one_reach": lambda: CONTHER(
        "ContextTransformerPolicy",
        _env("UR3Reach-v0", None),
        policy_kwargs=small(),
        action_noise=_noise(),
        **TRAIN,
        **CONTHER_0_3_0,
    ),
    "td3_context_reach_k3": lambda: TD3(
        "ContextTransformerPolicy", _env("UR3Reach-v0", 3), policy_kwargs=small(), action_noise=_noise(), **TRAIN, **TD3_2_9
    ),
    "sac_context_reach_k3": lambda: SAC("ContextTransformerPolicy", _env("UR3Reach-v0", 3), policy_kwargs=small(), **TRAIN),
    "tqc_context_reach_k3": lambda: TQC(
        "ContextTransformerPolicy", _env("UR3Reach-v0", 3), policy_kwargs=small(n_quantiles=5), **TRAIN
    ),
    "conther_v1_circle_k3": lambda: CONTHER(
        "ContextTransformerPolicy",
        _env("UR3Circle-v0", 3),
        policy_kwargs=small(),
        action_noise=_noise(),
        **TRAIN,
        **CONTHER_0_3_0,
    ),
}


def _observations(model: Any, n: int = 16) -> dict[str, np.ndarray]:
    """A fixed batch: the env's own observations along a seeded random walk."""
    env = model.get_env()
    env.seed(123)
    obs = env.reset()
    rng = np.random.default_rng(7)
    rows = []
    for _ in range(n):
        obs, *_ = env.step(rng.uniform(-1, 1, (1, 6)).astype(np.float32))
        rows.append(obs)
    return {key: np.concatenate([row[key] for row in rows]) for key in rows[0]}


def _hex(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array, dtype=np.float32).tobytes()).hexdigest()


def fingerprint(name: str, models: Path | None = None) -> dict[str, Any]:
    """Train case ``name`` and return its fingerprint; with ``models``, also save the model and its actions there."""
    threads = th.get_num_threads()
    th.set_num_threads(1)  # the recorded numbers are one thread's
    try:
        return _fingerprint(name, models)
    finally:
        th.set_num_threads(threads)


def _fingerprint(name: str, models: Path | None) -> dict[str, Any]:
    model = CASES[name]()
    model.learn(STEPS)
    obs = _observations(model)
    actions, _ = model.predict(obs, deterministic=True)
    if models is not None:
        models.mkdir(parents=True, exist_ok=True)
        model.save(models / f"{name}.zip")
        np.savez(models / f"{name}.npz", actions=actions, **{f"obs_{key}": value for key, value in obs.items()})
    tensors, _ = model.policy.obs_to_tensor(obs)
    with th.no_grad():
        q_values = model.critic(tensors, th.as_tensor(actions))
    q = th.cat(q_values, dim=1) if isinstance(q_values, tuple) else q_values.flatten(1)
    state = model.policy.state_dict()
    return {
        "n_updates": int(model._n_updates),
        "parameters": {key: _hex(value.numpy()) for key, value in sorted(state.items())},
        "parameter_sum": float(sum(value.double().sum() for value in state.values())),
        "actions": actions.astype(np.float32).tolist(),
        "actions_hash": _hex(actions),
        "q_hash": _hex(q.numpy()),
    }


#: Models saved by earlier versions, with the actions they gave at their save (tests/data/legacy).
LEGACY = {"conther_0.2.0_reach_k3": CONTHER, "conther_0.3.0_reach_k3": CONTHER, "conther_0.4.0_reach_k3": CONTHER}
LEGACY |= {"tqc_0.3.0_reach_k3": TQC}


def legacy_actions(name: str) -> np.ndarray:
    """What the code that runs does with legacy model ``name`` on its saved observations (deterministic actions)."""
    folder = Path(__file__).resolve().parent / "data" / "legacy"
    saved = np.load(folder / f"{name}.npz")
    obs = {key.removeprefix("obs_"): saved[key] for key in saved.files if key.startswith("obs_")}
    model = LEGACY[name].load(folder / f"{name}.zip", env=_env("UR3Reach-v0", 3), device="cpu")
    return model.predict(obs, deterministic=True)[0]


def loaded_actions() -> dict[str, str]:
    """The hashes of :func:`legacy_actions` for every legacy model: a record's ``loaded_actions``."""
    return {name: _hex(legacy_actions(name)) for name in LEGACY}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", type=Path, required=True, help="the JSON file to add this machine's record to")
    parser.add_argument("--code", required=True, help="which code this is, e.g. 'sb3_conther 0.3.0 (5afc89c)'")
    parser.add_argument("--models", type=Path, default=None, help="also save these cases' models and actions here")
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = parser.parse_args()
    here = machine.identity()
    file = json.loads(args.write.read_text()) if args.write.exists() else {"code": args.code, "steps": STEPS, "machines": []}
    if (file["code"], file["steps"]) != (args.code, STEPS):
        parser.error(f"{args.write} holds {file['code']} at {file['steps']} steps, not {args.code} at {STEPS}: use a new file")
    # This machine's record replaces any earlier one of the same machine; the others stay.
    others = [record for record in file["machines"] if machine.differences(record["machine"], here)]
    cases = {name: fingerprint(name, args.models) for name in args.cases}
    written_by = f"tests/fingerprints.py, {datetime.date.today().isoformat()}"
    record = {"machine": here, "written_by": written_by, "cases": cases, "loaded_actions": loaded_actions()}
    file["machines"] = [record, *others]
    args.write.write_text(json.dumps(file, indent=1) + "\n")
    print(f"wrote {len(cases)} fingerprints of {here['cpu']} to {args.write}; it holds {len(file['machines'])} machines")


if __name__ == "__main__":
    main()
