"""The edge cases SB3's own HER tests cover, with ContextHerReplayBuffer in place of HerReplayBuffer.

On a space with no window the buffer must behave as HerReplayBuffer: same algorithms, image and
vector goals, every strategy as string and enum, full buffers, save/load with and without truncation.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG, DQN, SAC, TD3
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import SubprocVecEnv
from stable_baselines3.her.goal_selection_strategy import GoalSelectionStrategy

from sb3_conther import ContextHerReplayBuffer, GoalStrategy


def bit_env(continuous: bool = True, image: bool = False, n_bits: int = 4) -> Any:
    return lambda: BitFlippingEnv(n_bits=n_bits, continuous=continuous, image_obs_space=image)


def small(model_class: type, env: Any, **kwargs: Any) -> Any:
    settings: dict[str, Any] = dict(
        replay_buffer_class=ContextHerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=2, goal_selection_strategy="future"),
        train_freq=4,
        gradient_steps=1,
        policy_kwargs=dict(net_arch=[32]),
        learning_starts=60,
        buffer_size=5000,
        batch_size=32,
        seed=0,
    )
    settings.update(kwargs)
    return model_class("MultiInputPolicy", env, **settings)


def checked_batch(buffer: ContextHerReplayBuffer, env: BitFlippingEnv, size: int = 64) -> Any:
    """
    A sampled batch whose shapes are the env's and whose rewards are recomputed here, independently.

    BitFlippingEnv pays 0 when the achieved bits equal the desired ones and -1 otherwise (vectors
    or images alike); a relabelled row must be paid for its new goal.
    """
    np.random.seed(1)
    data = buffer.sample(size)
    for part in (data.observations, data.next_observations):
        for key, subspace in env.observation_space.spaces.items():
            assert tuple(part[key].shape) == (size, *subspace.shape), key
    action_shape = (size, 1) if isinstance(env.action_space, spaces.Discrete) else (size, env.action_space.shape[0])
    assert tuple(data.actions.shape) == action_shape
    achieved = data.next_observations["achieved_goal"].cpu().numpy().reshape(size, -1)
    desired = data.observations["desired_goal"].cpu().numpy().reshape(size, -1)
    np.testing.assert_array_equal(data.rewards.cpu().numpy().ravel(), -np.any(achieved != desired, axis=1).astype(np.float32))
    # The relabelled goal is the same at t and t+1 (it is one target for the transition).
    np.testing.assert_array_equal(data.observations["desired_goal"].cpu(), data.next_observations["desired_goal"].cpu())
    # Relabelling happened: with n_sampled_goal=2, 2 of 3 rows carry an achieved goal, so some pay 0.
    assert 0 < int((data.rewards == 0).sum()) < size
    return data


@pytest.mark.parametrize("model_class", [SAC, TD3, DDPG, DQN])
@pytest.mark.parametrize("image", [False, True])
def test_algorithms_and_goal_types(model_class: type, image: bool) -> None:
    env_fn = bit_env(continuous=model_class is not DQN, image=image)
    model = small(model_class, make_vec_env(env_fn, 1), replay_buffer_kwargs=dict(n_sampled_goal=2, copy_info_dict=True))
    assert model.replay_buffer.window_len is None
    model.learn(120)
    checked_batch(model.replay_buffer, env_fn())
    _, lengths = evaluate_policy(model, Monitor(env_fn()), n_eval_episodes=2, return_episode_rewards=True)
    assert all(1 <= n <= 4 for n in lengths)  # BitFlippingEnv(n_bits=4) ends after at most 4 steps


def test_subprocess_envs() -> None:
    env = make_vec_env(bit_env(), n_envs=2, vec_env_cls=SubprocVecEnv)
    try:
        model = small(TD3, env)
        model.learn(120)
        buffer = model.replay_buffer
        # Both env columns were stored, 60 steps each, in episodes of at most n_bits steps.
        assert buffer.pos == 60
        for column in (0, 1):
            lengths = buffer.ep_length[: buffer.pos, column]
            assert lengths.max() <= 4 and (lengths > 0).sum() > 50
        # Rewards of relabelled rows come from the subprocess envs' compute_reward: recomputed here.
        checked_batch(buffer, bit_env()())
    finally:
        env.close()


@pytest.mark.parametrize(
    "strategy",
    ["final", "episode", "future", "next", *GoalSelectionStrategy, GoalStrategy.NEXT],
)
def test_every_strategy(strategy: Any) -> None:
    """Each strategy draws the new goal from its own part of the episode (next_observations' achieved goals)."""
    model = small(SAC, make_vec_env(bit_env(), 2), replay_buffer_kwargs=dict(goal_selection_strategy=strategy))
    parsed = GoalStrategy.parse(strategy)
    assert model.replay_buffer.goal_strategy == parsed
    model.learn(120)
    buffer = model.replay_buffer
    checked_batch(buffer, bit_env()())
    rows, columns = np.nonzero(buffer.ep_length[: buffer.pos] > 0)
    np.random.seed(2)
    goals = buffer._new_targets(rows, columns)
    achieved = buffer.next_observations["achieved_goal"]
    for row, column, goal in zip(rows, columns, goals, strict=True):
        start, length = buffer.ep_start[row, column], buffer.ep_length[row, column]
        t = row - start
        allowed = {
            GoalStrategy.FINAL: [length - 1],
            GoalStrategy.NEXT: [t],  # next_observations[t] is step t+1
            GoalStrategy.FUTURE: range(t, length),
            GoalStrategy.EPISODE: range(length),
        }[parsed]
        assert any(np.array_equal(goal, achieved[start + i, column]) for i in allowed), (row, column, parsed)
    if parsed == GoalStrategy.FINAL:
        ends = buffer.ep_start[rows, columns] + buffer.ep_length[rows, columns] - 1
        np.testing.assert_array_equal(goals, achieved[ends, columns])


@pytest.mark.parametrize("model_class", [TD3, DQN])
def test_model_save_load(tmp_path: Any, model_class: type) -> None:
    env = make_vec_env(bit_env(continuous=model_class is not DQN), 2)
    model = small(model_class, env)
    model.learn(120)
    obs = env.reset()
    th.manual_seed(0)
    model.policy.load_state_dict({name: th.rand_like(p) for name, p in model.policy.state_dict().items()})
    actions, _ = model.predict(obs, deterministic=True)
    params = {name: p.clone() for name, p in model.policy.state_dict().items()}
    model.save(tmp_path / "model.zip")
    loaded = model_class.load(tmp_path / "model.zip", env=env, custom_objects=dict(learning_rate=2e-5))
    assert loaded.learning_rate == 2e-5
    for name, p in loaded.policy.state_dict().items():
        assert th.equal(p, params[name])
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], actions)
    assert isinstance(loaded.replay_buffer, ContextHerReplayBuffer)
    loaded.learn(120)


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("truncate", [False, True])
def test_replay_buffer_save_load(tmp_path: Any, n_envs: int, truncate: bool) -> None:
    model = small(SAC, make_vec_env(bit_env(), n_envs), learning_starts=100)
    model.learn(150)
    old = model.replay_buffer
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    del model.replay_buffer
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.load_replay_buffer(tmp_path / "buffer.pkl", truncate_last_traj=truncate)
    truncation_warnings = [w for w in caught if "will be truncated" in str(w.message)]
    open_episode = bool((old._current_ep_start != old.pos).any())
    assert len(truncation_warnings) == int(truncate and open_episode)
    new = model.replay_buffer
    pos = new.pos
    for key in ("observation", "desired_goal", "achieved_goal"):
        np.testing.assert_array_equal(old.observations[key][:pos], new.observations[key][:pos])
        np.testing.assert_array_equal(old.next_observations[key][:pos], new.next_observations[key][:pos])
    np.testing.assert_array_equal(old.actions[:pos], new.actions[:pos])
    np.testing.assert_array_equal(old.dones[: pos - 1], new.dones[: pos - 1])
    model.learn(100, reset_num_timesteps=truncate)


def test_full_buffer_never_samples_overwritten_episodes() -> None:
    n_bits, n_envs = 4, 2
    model = small(SAC, make_vec_env(bit_env(n_bits=n_bits), n_envs), learning_starts=n_bits * n_envs, buffer_size=20)
    model.learn(200)
    buffer = model.replay_buffer
    assert buffer.full
    # Every valid row belongs to an episode whose steps all lie in the buffer, in order.
    for row, col in zip(*np.nonzero(buffer.ep_length > 0), strict=True):
        start, length = buffer.ep_start[row, col], buffer.ep_length[row, col]
        rows = (start + np.arange(length)) % buffer.buffer_size
        assert np.all(buffer.ep_start[rows, col] == start)
        assert buffer.dones[rows[-1], col] and not np.any(buffer.dones[rows[:-1], col])
