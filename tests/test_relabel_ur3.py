"""HER on the four UR3 tasks: relabelled samples tell one story (no goal copies, per-step obstacle offsets)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import TD3
from stable_baselines3.common.vec_env import DummyVecEnv

import conther_envs  # noqa: F401
from sb3_conther import ContextHerReplayBuffer, ContextWindowWrapper
from tests.test_envs_trajectory import reference_reward as trajectory_reward

#: id -> episode length
LENGTHS = {"UR3Reach-v0": 50, "UR3Sinusoid-v0": 50, "UR3Circle-v0": 100, "UR3Spiral-v0": 100}
K = 6


def reach_reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """0 within 0.1 m of the target, else -1 (paper, section IV-B), independently of the env."""
    return np.where(np.sqrt(np.sum((achieved - desired) ** 2, axis=-1)) <= 0.1, 0.0, -1.0)


class RecordWindows(gym.Wrapper):
    """Every window the wrapper showed, keyed by its last observation step (unique per step of these envs)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.seen: dict[bytes, dict[str, np.ndarray]] = {}

    def _keep(self, obs: dict[str, np.ndarray]) -> None:
        self.seen[key_of(obs["observation"][-1])] = {k: np.array(v, copy=True) for k, v in obs.items()}

    def reset(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict]:
        obs, info = self.env.reset(**kwargs)
        self._keep(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        obs, *rest = self.env.step(action)
        self._keep(obs)
        return (obs, *rest)  # type: ignore[return-value]


def key_of(step: np.ndarray) -> bytes:
    return np.round(np.asarray(step, np.float64), 9).tobytes()


def copies(vector: np.ndarray, points: np.ndarray) -> bool:
    """Whether ``vector`` holds any of ``points`` (n, 3) as three consecutive values."""
    triples = np.lib.stride_tricks.sliding_window_view(vector, 3)
    return bool(np.any(np.all(np.abs(triples[:, None] - points[None]) < 1e-9, axis=-1)))


@pytest.fixture(scope="module", params=list(LENGTHS))
def sampled(request: pytest.FixtureRequest) -> dict[str, Any]:
    env_id = request.param
    recorder = RecordWindows(ContextWindowWrapper(gym.make(env_id), context_len=K))
    model = TD3(
        "MultiInputPolicy",
        DummyVecEnv([lambda: recorder]),
        buffer_size=1000,
        learning_starts=10**9,  # random actions, no gradient step: only the buffer is filled
        replay_buffer_class=ContextHerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
        policy_kwargs=dict(net_arch=[8]),
        seed=0,
    )
    model.learn(3 * LENGTHS[env_id])
    np.random.seed(0)
    data = model.replay_buffer.sample(400)  # type: ignore[union-attr]
    return {
        "env_id": env_id,
        "buffer": model.replay_buffer,
        "seen": recorder.seen,
        "obs": {k: v.numpy().astype(np.float64) for k, v in data.observations.items()},
        "next_obs": {k: v.numpy().astype(np.float64) for k, v in data.next_observations.items()},
        "rewards": data.rewards.numpy().ravel(),
    }


def originals(sampled: dict[str, Any], part: str) -> dict[str, np.ndarray]:
    """The windows the env showed for each sampled row (before relabelling)."""
    rows = [sampled["seen"][key_of(window[-1])] for window in sampled[part]["observation"]]
    return {key: np.stack([row[key] for row in rows]) for key in rows[0]}


def test_no_row_shows_a_goal_its_desired_goal_no_longer_has(sampled: dict[str, Any]) -> None:
    relabelled_steps = 0
    for part in ("obs", "next_obs"):
        original = originals(sampled, part)
        obs, goals = sampled[part]["observation"], sampled[part]["desired_goal"]
        # The observation windows are the env's, exactly; only goals are rewritten.
        np.testing.assert_array_equal(obs, original["observation"])
        for row in range(len(obs)):
            for step in range(K + 1):
                old = original["desired_goal"][row, step].reshape(-1, 3)
                if np.array_equal(goals[row, step], original["desired_goal"][row, step]):
                    continue
                relabelled_steps += 1
                # Window step by window step: nothing in the observation repeats the goal that was replaced.
                assert not copies(obs[row, step], old), (sampled["env_id"], part, row, step)
    assert relabelled_steps > 0.6 * 2 * 400 * (K + 1)


def test_relabelled_windows_carry_one_target_and_each_steps_offsets(sampled: dict[str, Any]) -> None:
    obs, next_obs = sampled["obs"], sampled["next_obs"]
    original, next_original = originals(sampled, "obs"), originals(sampled, "next_obs")
    relabelled = np.abs(obs["desired_goal"] - original["desired_goal"]).max(axis=(1, 2)) > 1e-9
    assert 0.6 < relabelled.mean() < 0.95  # HER ratio 4/5
    buffer = sampled["buffer"]
    stored = buffer.next_observations["achieved_goal"][: buffer.pos].reshape(-1, 3)
    moving = 0
    for row in np.flatnonzero(relabelled):
        target = obs["desired_goal"][row, -1, :3]
        assert np.min(np.abs(stored - target).max(axis=1)) < 1e-9  # an achieved goal of the buffer
        for goals, before in (
            (obs["desired_goal"][row], original["desired_goal"][row]),
            (next_obs["desired_goal"][row], next_original["desired_goal"][row]),
        ):
            points, old = goals.reshape(K + 1, -1, 3), before.reshape(K + 1, -1, 3)
            np.testing.assert_allclose(points[:, 0], np.broadcast_to(target, (K + 1, 3)), atol=1e-12)
            # obstacle_i' = obstacle_i + (new target - target_i), in every step i.
            np.testing.assert_allclose(points[:, 1:] - points[:, :1], old[:, 1:] - old[:, :1], atol=1e-9)
            moving += points.shape[1] > 1 and not np.allclose(points[0, 1:] - points[0, 0], points[-1, 1:] - points[-1, 0])
    if sampled["env_id"] != "UR3Reach-v0":
        # The obstacles circle about their axes, so their offsets change inside nearly every window.
        assert moving > relabelled.sum()


def test_rewards_are_the_formula_on_the_next_step(sampled: dict[str, Any]) -> None:
    achieved, goal = sampled["next_obs"]["achieved_goal"], sampled["next_obs"]["desired_goal"][:, -1]
    formula = reach_reward if sampled["env_id"] == "UR3Reach-v0" else trajectory_reward
    rewards = sampled["rewards"]
    np.testing.assert_array_equal(rewards, formula(achieved, goal))
    assert len(set(rewards)) >= 2  # relabelling produced goals reached and not
