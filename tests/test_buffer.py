"""ContextHerReplayBuffer against the windows ContextWindowWrapper produced in the same rollouts."""

from __future__ import annotations

import pickle
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import TD3, HerReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from stable_baselines3.her.goal_selection_strategy import GoalSelectionStrategy

from conther_envs.trajectory import translate_with_target
from sb3_conther import ContextHerReplayBuffer, ContextWindowWrapper, GoalStrategy
from tests.counting_env import CountingGoalEnv, CountingRelabelEnv

KEYS = ("observation", "achieved_goal", "desired_goal")


class RecordWindows(gym.Wrapper):
    """Keeps every windowed observation the wrapper returned, keyed by (column, episode, step)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.seen: dict[tuple[int, int, int], dict[str, np.ndarray]] = {}

    def _keep(self, obs: dict[str, np.ndarray]) -> None:
        c, e, t = (int(v) for v in obs["observation"][-1, :3])
        self.seen[(c, e, t)] = {key: np.array(value, copy=True) for key, value in obs.items()}

    def reset(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict]:
        obs, info = self.env.reset(**kwargs)
        self._keep(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._keep(obs)
        return obs, reward, terminated, truncated, info


def make_env(k: int, n_envs: int, env_cls: type[CountingGoalEnv] = CountingGoalEnv, past_actions: bool = False) -> DummyVecEnv:
    return DummyVecEnv(
        [
            lambda c=c: RecordWindows(ContextWindowWrapper(env_cls(column=c), context_len=k, past_actions=past_actions))
            for c in range(n_envs)
        ]
    )


def fill(
    k: int,
    n_envs: int,
    steps_per_env: int = 100,
    buffer_size: int = 40,
    env_cls: type[CountingGoalEnv] = CountingGoalEnv,
    past_actions: bool = False,
    **buffer_kwargs: Any,
) -> tuple[TD3, DummyVecEnv]:
    """Random-action rollouts stored through SB3's own collection path (no gradient step)."""
    env = make_env(k, n_envs, env_cls, past_actions)
    model = TD3(
        "MultiInputPolicy",
        env,
        buffer_size=buffer_size,
        learning_starts=10**9,
        replay_buffer_class=ContextHerReplayBuffer,
        replay_buffer_kwargs=buffer_kwargs,
        policy_kwargs=dict(net_arch=[8]),
        seed=0,
    )
    model.learn(steps_per_env * n_envs)
    return model, env


def records(env: DummyVecEnv) -> dict[tuple[int, int, int], dict[str, np.ndarray]]:
    seen: dict[tuple[int, int, int], dict[str, np.ndarray]] = {}
    for sub in env.envs:
        assert isinstance(sub, RecordWindows)
        seen.update(sub.seen)
    return seen


def sample(buffer: ContextHerReplayBuffer, batch_size: int, seed: int = 0, **kwargs: Any) -> dict[str, Any]:
    np.random.seed(seed)
    data = buffer.sample(batch_size, **kwargs)
    return {
        "obs": {key: value.numpy() for key, value in data.observations.items()},
        "next_obs": {key: value.numpy() for key, value in data.next_observations.items()},
        "rewards": data.rewards.numpy().ravel(),
        "dones": data.dones.numpy().ravel(),
        "actions": data.actions.numpy(),
    }


def step_id(window: np.ndarray) -> tuple[int, int, int]:
    c, e, t = (int(v) for v in window[-1, :3])
    return c, e, t


def episode_length(seen: dict[tuple[int, int, int], Any], c: int, e: int) -> int:
    return max(t for (cc, ee, t) in seen if cc == c and ee == e)


@pytest.mark.parametrize("k", [0, 1, 3, 6])
@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("past_actions", [False, True])
def test_windows_equal_the_wrappers(k: int, n_envs: int, past_actions: bool) -> None:
    model, env = fill(k, n_envs, goal_selection_strategy="future", n_sampled_goal=4, past_actions=past_actions)
    buffer = model.replay_buffer
    assert isinstance(buffer, ContextHerReplayBuffer)
    # Wrapped around at least twice, and single steps stored only.
    assert model.num_timesteps // n_envs >= 2 * buffer.buffer_size
    assert buffer.observations["observation"].shape == (buffer.buffer_size, n_envs, 6 if past_actions else 4)
    seen = records(env)
    batch = 600
    data = sample(buffer, batch)
    n_real = batch - int(buffer.her_ratio * batch)
    lengths_seen = set()
    ends = {True: 0, False: 0}  # last steps of terminated / truncated episodes
    for i in range(batch):
        c, e, t = step_id(data["obs"]["observation"][i])
        length = episode_length(seen, c, e)
        lengths_seen.add(length)
        expected, expected_next = seen[(c, e, t)], seen[(c, e, t + 1)]
        assert data["obs"]["observation"].shape[1] == k + 1
        # Relabelled or not, the observations (past actions included) are the wrapper's.
        for key in ("observation", "achieved_goal"):
            np.testing.assert_array_equal(data["obs"][key][i], expected[key])
            np.testing.assert_array_equal(data["next_obs"][key][i], expected_next[key])
        if past_actions:
            # Independently of the wrapper: the next step's past action is the action stored for this transition.
            np.testing.assert_array_equal(data["next_obs"]["observation"][i, -1, 4:], data["actions"][i])
            # CountingGoalEnv keeps the previous action's first component, rounded, at column 3; zeros at reset.
            np.testing.assert_allclose(data["obs"]["observation"][i, :, 4], data["obs"]["observation"][i, :, 3], atol=5e-4)
        terminated = t + 1 == length and e % 3 == 0
        assert data["dones"][i] == float(terminated)
        ends[terminated] += t + 1 == length
        if i < n_real:
            np.testing.assert_array_equal(data["obs"]["desired_goal"][i], expected["desired_goal"])
            np.testing.assert_array_equal(data["next_obs"]["desired_goal"][i], expected_next["desired_goal"])
        else:
            goal = data["obs"]["desired_goal"][i]
            # One new goal in every position, the same at t and t+1 ...
            np.testing.assert_array_equal(goal, np.repeat(goal[-1:], k + 1, axis=0))
            np.testing.assert_array_equal(data["next_obs"]["desired_goal"][i], goal)
            # ... achieved in the same episode, at or after the achieved goal of step t+1.
            gc, ge, gt = (int(v) for v in goal[-1])
            assert (gc, ge) == (c, e) and t + 1 <= gt <= length
        # Rewards recomputed here: 0 when the next achieved goal is on the goal's target, else -1.
        distance = np.linalg.norm(data["next_obs"]["achieved_goal"][i] - data["obs"]["desired_goal"][i, -1, :3])
        assert data["rewards"][i] == (0.0 if distance <= 0.5 else -1.0)
    # The batch covered short episodes (shorter than K), terminations and truncations.
    assert {1, 2} <= lengths_seen and ends[True] > 0 and ends[False] > 0


@pytest.mark.parametrize("strategy", ["final", "next", "episode", GoalStrategy.NEXT, GoalSelectionStrategy.FINAL])
def test_relabelled_goal_sources(strategy: Any) -> None:
    model, env = fill(3, 2, goal_selection_strategy=strategy, n_sampled_goal=1_000_000)
    seen = records(env)
    data = sample(model.replay_buffer, 400)
    name = GoalStrategy.parse(strategy)
    successes = 0
    for i in range(1, 400):  # index 0 is the one real sample
        c, e, t = step_id(data["obs"]["observation"][i])
        length = episode_length(seen, c, e)
        gc, ge, gt = (int(v) for v in data["obs"]["desired_goal"][i, -1])
        assert (gc, ge) == (c, e)
        if name == GoalStrategy.FINAL:
            assert gt == length
        elif name == GoalStrategy.NEXT:
            assert gt == t + 1
        else:
            assert 0 <= gt <= length
        successes += data["rewards"][i] == 0.0
        np.testing.assert_array_equal(data["rewards"][i], 0.0 if gt == t + 1 else -1.0)
    if name == GoalStrategy.NEXT:
        # The paper's K+2 rule makes every relabelled window a success.
        assert successes == 399


@pytest.mark.parametrize("hook", ["env", "conther_envs.trajectory:translate_with_target", translate_with_target])
def test_obstacles_keep_their_offsets(hook: Any) -> None:
    """Section IV-C per window step: target_i' = new target, obstacle_i' = obstacle_i + (new target - target_i)."""
    kwargs = {} if hook == "env" else {"relabel_goal": hook}
    model, env = fill(3, 2, env_cls=CountingRelabelEnv, n_sampled_goal=4, **kwargs)
    buffer = model.replay_buffer
    data = sample(buffer, 300)
    n_real = 300 - int(buffer.her_ratio * 300)
    seen = records(env)
    moving = 0
    for i in range(n_real, 300):
        c, e, t = step_id(data["obs"]["observation"][i])
        for part, step in (("obs", t), ("next_obs", t + 1)):
            goal = data[part]["desired_goal"][i].reshape(4, 3, 3)  # (window, points, xyz)
            original = seen[(c, e, step)]["desired_goal"].reshape(4, 3, 3)
            # One new target in every step of both windows ...
            np.testing.assert_array_equal(goal[:, 0], np.broadcast_to(data["obs"]["desired_goal"][i, -1, :3], (4, 3)))
            # ... and each step's obstacles keep that step's own offsets to it.
            np.testing.assert_allclose(goal[:, 1:] - goal[:, :1], original[:, 1:] - original[:, :1], atol=1e-5)
        moving += not np.allclose(goal[0, 1:] - goal[0, :1], goal[-1, 1:] - goal[-1, :1])
        length = episode_length(seen, c, e)
        assert t + 1 <= int(goal[-1, 0, 2]) <= length
        # The reward is the env's, from the next achieved goal and the relabelled goal of step t+1.
        next_goal = data["next_obs"]["desired_goal"][i, -1]
        expected = env.envs[0].unwrapped.compute_reward(data["next_obs"]["achieved_goal"][i], next_goal, {})
        assert data["rewards"][i] == expected
    assert moving > 100  # the offsets do change inside most windows, so the check above has teeth


def test_compound_goal_without_rule_is_rejected() -> None:
    env = DummyVecEnv([lambda: ContextWindowWrapper(CountingGoalEnv(n_obstacles=2), 3)])
    with pytest.raises(ValueError, match="relabel_goal"):
        ContextHerReplayBuffer(10, env.observation_space, env.action_space, env)  # type: ignore[arg-type]


def test_vecnormalize_applies_to_windows() -> None:
    model, _ = fill(3, 1, n_sampled_goal=4)
    norm = VecNormalize(make_env(3, 1), norm_obs=True, norm_reward=False)
    norm.reset()
    for _ in range(30):
        norm.step(np.array([norm.action_space.sample()]))
    raw = sample(model.replay_buffer, 64, seed=3)
    normalized = sample(model.replay_buffer, 64, seed=3, env=norm)
    for part in ("obs", "next_obs"):
        expected = norm.normalize_obs(raw[part])
        assert isinstance(expected, dict)
        for key in KEYS:
            np.testing.assert_allclose(normalized[part][key], expected[key], rtol=1e-6)
    assert norm.obs_rms["observation"].mean.shape == (4, 4)  # type: ignore[index]


def test_no_relabelling_is_td3_context() -> None:
    model, env = fill(6, 2, n_sampled_goal=0)
    seen = records(env)
    data = sample(model.replay_buffer, 200)
    for i in range(200):
        key = step_id(data["obs"]["observation"][i])
        np.testing.assert_array_equal(data["obs"]["desired_goal"][i], seen[key]["desired_goal"])
        assert data["rewards"][i] == -1.0


def test_without_window_it_is_her() -> None:
    """Filled with the same transitions, both buffers return the same batches under the same seed."""
    env = DummyVecEnv([lambda c=c: CountingGoalEnv(column=c) for c in range(2)])
    kwargs = dict(n_sampled_goal=3, goal_selection_strategy="future")
    her = HerReplayBuffer(30, env.observation_space, env.action_space, env, n_envs=2, **kwargs)  # type: ignore[arg-type]
    ours = ContextHerReplayBuffer(30, env.observation_space, env.action_space, env, n_envs=2, **kwargs)  # type: ignore[arg-type]
    assert ours.window_len is None
    obs = env.reset()
    for _ in range(80):
        actions = np.array([env.action_space.sample() for _ in range(2)])
        next_obs, rewards, dones, infos = env.step(actions)
        stored_next = {key: value.copy() for key, value in next_obs.items()}  # type: ignore[union-attr]
        for i, done in enumerate(dones):
            if done:
                for key in KEYS:
                    stored_next[key][i] = infos[i]["terminal_observation"][key]
        for buffer in (her, ours):
            buffer.add(obs, stored_next, actions, rewards, dones, infos)  # type: ignore[arg-type]
        obs = next_obs
    a, b = sample(her, 128, seed=5), sample(ours, 128, seed=5)  # type: ignore[arg-type]
    for part in ("obs", "next_obs"):
        for key in KEYS:
            np.testing.assert_array_equal(a[part][key], b[part][key])
    for key in ("rewards", "dones", "actions"):
        np.testing.assert_array_equal(a[key], b[key])


def test_buffer_and_model_round_trip(tmp_path: Any) -> None:
    model, env = fill(6, 2, n_sampled_goal=4)
    before = sample(model.replay_buffer, 256, seed=11)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = TD3.load(tmp_path / "model", env=env)
    loaded.load_replay_buffer(tmp_path / "buffer", truncate_last_traj=False)
    buffer = loaded.replay_buffer
    assert isinstance(buffer, ContextHerReplayBuffer) and buffer.window_len == 7
    after = sample(buffer, 256, seed=11)
    for part in ("obs", "next_obs"):
        for key in KEYS:
            np.testing.assert_array_equal(before[part][key], after[part][key])
    np.testing.assert_array_equal(before["rewards"], after["rewards"])
    # A hook given by name survives pickling.
    hooked, _ = fill(3, 1, env_cls=CountingRelabelEnv, relabel_goal="conther_envs.trajectory:translate_with_target")
    clone = pickle.loads(pickle.dumps(hooked.replay_buffer))
    clone.set_env(hooked.get_env())
    np.testing.assert_array_equal(
        sample(clone, 64, seed=2)["obs"]["desired_goal"], sample(hooked.replay_buffer, 64, seed=2)["obs"]["desired_goal"]
    )


def test_truncate_last_trajectory_after_reload(tmp_path: Any) -> None:
    # 37 steps stop inside an episode (lengths cycle 3, 1, 9, 2, 5, ...).
    model, env = fill(3, 1, steps_per_env=37, buffer_size=200)
    buffer = model.replay_buffer
    assert isinstance(buffer, ContextHerReplayBuffer)
    assert buffer._current_ep_start[0] != buffer.pos
    last_start = int(buffer._current_ep_start[0])
    model.save_replay_buffer(tmp_path / "buffer")
    model.load_replay_buffer(tmp_path / "buffer", truncate_last_traj=True)
    buffer = model.replay_buffer
    assert isinstance(buffer, ContextHerReplayBuffer)
    # The cut episode can now be sampled; its last step is a timeout, not a terminal.
    assert buffer.ep_length[last_start, 0] == buffer.pos - last_start
    assert buffer.timeouts[buffer.pos - 1, 0]
    seen = records(env)
    rows = np.arange(last_start, buffer.pos)
    real, _ = buffer._windows(rows, np.zeros_like(rows))
    for i in range(len(rows)):
        window = real["observation"][i]
        c, e, t = step_id(window)
        np.testing.assert_array_equal(window, seen[(c, e, t)]["observation"])
    np.random.seed(0)
    buffer.sample(32)


def test_sampling_before_first_episode_ends() -> None:
    env = DummyVecEnv([lambda: ContextWindowWrapper(CountingGoalEnv(lengths=(50,)), 2)])
    buffer = ContextHerReplayBuffer(100, env.observation_space, env.action_space, env)  # type: ignore[arg-type]
    obs = env.reset()
    next_obs, rewards, dones, infos = env.step(np.zeros((1, 2)))
    buffer.add(obs, next_obs, np.zeros((1, 2)), rewards, dones, infos)  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="end of the first episode"):
        buffer.sample(4)


def box(*shape: int) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape, np.float32)


@pytest.mark.parametrize(
    ("space", "message"),
    [
        (box(3), "Dict"),
        (spaces.Dict({"observation": box(3), "goal": box(3)}), "achieved_goal"),
        (spaces.Dict({"observation": box(5, 3), "achieved_goal": box(3), "desired_goal": box(7, 3)}), "different lengths"),
        (spaces.Dict({"observation": box(7, 3), "achieved_goal": box(7, 3), "desired_goal": box(7, 3)}), "current step only"),
        (spaces.Dict({"observation": box(7, 3), "achieved_goal": box(3), "desired_goal": box(3)}), "window both"),
    ],
)
def test_bad_spaces(space: spaces.Space, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ContextHerReplayBuffer(10, space, box(2), env=None)  # type: ignore[arg-type]


def test_bad_arguments() -> None:
    env = DummyVecEnv([lambda: ContextWindowWrapper(CountingGoalEnv(), 3)])
    make = lambda **kw: ContextHerReplayBuffer(10, env.observation_space, env.action_space, env, **kw)  # type: ignore[arg-type]  # noqa: E731
    with pytest.raises(ValueError, match="context_len=6"):
        make(context_len=6)
    with pytest.raises(ValueError, match="use one of"):
        make(goal_selection_strategy="later")
    with pytest.raises(ValueError, match="pickled"):
        make(relabel_goal=lambda g, a: g)
    with pytest.raises(ValueError, match="could not be imported"):
        make(relabel_goal="sb3_conther.core.buffers:no_such_rule")
    with pytest.raises(ValueError, match=">= 0"):
        make(n_sampled_goal=-1)
    with pytest.raises(ValueError, match="ContextWindowWrapper"):
        plain = DummyVecEnv([lambda: CountingGoalEnv()])
        ContextHerReplayBuffer(10, plain.observation_space, plain.action_space, plain, context_len=3)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("env_fn", "message"),
    [
        (lambda: gym.make("Pendulum-v1"), "Dict"),
        (lambda: CountingGoalEnv(), "context_len must be >= 0"),
    ],
)
def test_wrapper_rejects(env_fn: Any, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ContextWindowWrapper(env_fn(), context_len=-1 if "context_len" in message else 3)


def test_wrapper_windows_and_reward() -> None:
    env = ContextWindowWrapper(CountingGoalEnv(lengths=(9,)), context_len=3)
    obs, _ = env.reset()
    np.testing.assert_array_equal(obs["observation"][:, 2], [0, 0, 0, 0])
    for _ in range(5):
        obs, *_ = env.step(np.zeros(2))
    np.testing.assert_array_equal(obs["observation"][:, 2], [2, 3, 4, 5])
    np.testing.assert_array_equal(obs["desired_goal"][:, 2], [-102, -103, -104, -105])
    assert obs["achieved_goal"].shape == (3,)
    single = env.compute_reward(obs["achieved_goal"], obs["desired_goal"][-1], {})
    windowed = env.compute_reward(obs["achieved_goal"], obs["desired_goal"], {})
    assert single == windowed == -1.0
    batch = env.compute_reward(np.zeros((5, 3)), np.zeros((5, 4, 3)), {})
    np.testing.assert_array_equal(batch, np.zeros(5))
    with pytest.raises(ValueError, match="windows have 4"):
        env.compute_reward(np.zeros((5, 3)), np.zeros((5, 2, 3)), {})
    with pytest.raises(ValueError, match="already be windowed"):
        ContextWindowWrapper(env, context_len=2)


def test_wrapper_past_actions_follow_the_actions_taken_across_episodes() -> None:
    """Each step's observation ends with the action taken before it; zeros at reset, padded like the rest."""
    env = ContextWindowWrapper(CountingGoalEnv(lengths=(3, 4)), context_len=2, past_actions=True)
    assert env.observation_space["observation"].shape == (3, 6)
    np.testing.assert_array_equal(env.observation_space["observation"].low[-1, 4:], [-1, -1])
    rng = np.random.default_rng(0)
    for episode, length in enumerate((3, 4, 3)):
        obs, _ = env.reset()
        np.testing.assert_array_equal(obs["observation"][:, 4:], np.zeros((3, 2)))  # the first step, repeated
        taken = [np.zeros(2, np.float32)] * 3  # the padding: the first step's "previous action"
        for t in range(1, length + 1):
            action = rng.uniform(-1, 1, 2).astype(np.float32)
            obs, _, terminated, truncated, _ = env.step(action)
            taken.append(action)
            np.testing.assert_array_equal(obs["observation"][:, 4:], np.stack(taken[-3:]))
            np.testing.assert_array_equal(obs["observation"][:, 1], [episode] * 3)
            assert obs["observation"][-1, 2] == t
        assert terminated or truncated


def test_a_wrapper_pickled_before_past_actions_existed_steps_as_before() -> None:
    """An epoch checkpoint's envs from before the option (no ``past_actions`` in the state) resume without it."""
    env = ContextWindowWrapper(CountingGoalEnv(lengths=(3,)), context_len=2)
    reference = pickle.loads(pickle.dumps(env))
    env.reset(seed=0)
    reference.reset(seed=0)
    state = env.__dict__.copy()
    del state["past_actions"]  # what ContextWindowWrapper's instances held before the option
    old = ContextWindowWrapper.__new__(ContextWindowWrapper)
    old.__dict__.update(pickle.loads(pickle.dumps(state)))
    action = np.array([0.5, -0.5], np.float32)
    for first, second in zip(old.step(action)[:2], reference.step(action)[:2], strict=True):
        np.testing.assert_equal(first, second)
    assert old.observation_space["observation"].shape == (3, 4)


def test_past_actions_save_and_load_in_a_fresh_process(tmp_path: Any) -> None:
    import subprocess
    import sys
    from pathlib import Path

    from sb3_conther import CONTHER

    env = ContextWindowWrapper(CountingGoalEnv(), context_len=3, past_actions=True)
    model = CONTHER(
        "ContextTransformerPolicy",
        env,
        replay_buffer_class=ContextHerReplayBuffer,
        policy_kwargs=dict(d_model=16, n_heads=2, ff_dim=16, net_arch=[16]),
        learning_starts=20,
        batch_size=16,
        seed=0,
        device="cpu",
    )
    model.learn(60)
    model.save(tmp_path / "model.zip")
    obs = {key: np.stack([value] * 2) for key, value in env.reset()[0].items()}
    obs["observation"][1, -1, 4:] = [0.5, -0.25]  # the actor reads the past action
    np.savez(tmp_path / "obs.npz", **obs)
    actions, _ = model.predict(obs, deterministic=True)
    assert not np.array_equal(actions[0], actions[1])
    import torch as th

    script = f"""
import numpy as np
import torch as th
from sb3_conther import CONTHER, ContextWindowWrapper
from tests.counting_env import CountingGoalEnv
th.set_num_threads({th.get_num_threads()})  # as in this process: the same reductions, the same rounding
env = ContextWindowWrapper(CountingGoalEnv(), 3, past_actions=True)
model = CONTHER.load({str(tmp_path / "model.zip")!r}, env=env, device="cpu")
assert model.observation_space["observation"].shape == (4, 6)
np.save({str(tmp_path / "actions.npy")!r}, model.predict(dict(np.load({str(tmp_path / "obs.npz")!r})), deterministic=True)[0])
"""
    subprocess.run([sys.executable, "-c", script], check=True, cwd=Path(__file__).resolve().parents[1])
    np.testing.assert_array_equal(np.load(tmp_path / "actions.npy"), actions)
    # Without the option the spaces differ, and loading says so.
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        CONTHER.load(tmp_path / "model.zip", env=ContextWindowWrapper(CountingGoalEnv(), 3), device="cpu")


def test_bad_past_actions_are_refused_naming_the_option() -> None:
    with pytest.raises(TypeError, match="past_actions must be True or False"):
        ContextWindowWrapper(CountingGoalEnv(), context_len=3, past_actions="yes")  # type: ignore[arg-type]

    class DiscreteGoalEnv(CountingGoalEnv):
        def __init__(self) -> None:
            super().__init__()
            self.action_space = spaces.Discrete(3)  # type: ignore[assignment]

    with pytest.raises(ValueError, match=r"past_actions=True .* one-dimensional Box action space.*Pass past_actions=False"):
        ContextWindowWrapper(DiscreteGoalEnv(), context_len=3, past_actions=True)
    ContextWindowWrapper(DiscreteGoalEnv(), context_len=3)  # without the option, any action space


def test_past_actions_observation_bounds_hold_the_padding_for_any_action_bounds() -> None:
    from stable_baselines3.common.env_checker import check_env

    class PositiveActionsEnv(CountingGoalEnv):
        def __init__(self) -> None:
            super().__init__()
            self.action_space = spaces.Box(0.1, 1.0, (2,), np.float32)

    env = ContextWindowWrapper(PositiveActionsEnv(), context_len=2, past_actions=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)  # the zeros of "no action yet" lie inside
    np.testing.assert_array_equal(env.observation_space["observation"].high[-1, 4:], [1.0, 1.0])
    with pytest.warns(UserWarning):  # SB3's note on the windows' shape, nothing about bounds
        check_env(env)


def test_a_dict_buffer_on_windows_is_warned_about_with_its_memory_and_the_fix() -> None:
    """SB3's default buffer on UR3Reach's windows (K=6): whole windows of float64, 1e6 steps, against one step each."""
    import conther_envs  # noqa: F401  (registers UR3Reach-v0)
    from sb3_conther import CONTHER
    from sb3_conther.core.buffers import check_replay_buffer

    env = ContextWindowWrapper(gym.make("UR3Reach-v0"), context_len=6)
    space = env.observation_space
    assert space["observation"].shape == (7, 63) and space["desired_goal"].shape == (7, 3)
    # observation and next observation, float64: (7*63 + 7*3 + 3) values against (63 + 3 + 3) per step.
    whole, steps = 2 * 8 * 1_000_000 * (7 * 63 + 7 * 3 + 3) / 1e9, 2 * 8 * 1_000_000 * (63 + 3 + 3) / 1e9
    assert (round(whole, 1), round(steps, 1)) == (7.4, 1.1)
    model = CONTHER("ContextTransformerPolicy", env, buffer_size=1_000_000, replay_buffer_class=None, device="cpu")
    assert type(model.replay_buffer).__name__ == "DictReplayBuffer"  # built: the warning comes when training starts
    expected = (
        r"DictReplayBuffer stores every context window whole \(desired_goal \(7, 3\), achieved_goal \(3,\)\): "
        rf"{whole:.1f} GB of observations for 1,000,000 steps, against {steps:.1f} GB in sb3_conther\.ContextHerReplayBuffer"
        r".*Pass replay_buffer_class=ContextHerReplayBuffer"
    )
    with pytest.warns(UserWarning, match=expected):
        check_replay_buffer(model)
    with pytest.warns(UserWarning, match=expected):
        model.learn(2)
    # The context buffer and a window of one pass in silence.
    for buffer_class, given in ((ContextHerReplayBuffer, env), (None, gym.make("UR3Reach-v0"))):
        kwargs: dict[str, Any] = dict(replay_buffer_kwargs=dict(n_sampled_goal=0)) if buffer_class else {}
        quiet = CONTHER("ContextTransformerPolicy", given, buffer_size=100, replay_buffer_class=buffer_class, **kwargs)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_replay_buffer(quiet)


@pytest.mark.parametrize("strategy", ["next", "final"])
def test_a_buffer_pickled_with_the_strategy_in_the_parents_attribute_samples_as_before(strategy: str) -> None:
    """0.3.0 kept the GoalStrategy in HerReplayBuffer's goal_selection_strategy; that pickle loads and samples the same."""
    model, env = fill(3, 2, goal_selection_strategy=strategy, n_sampled_goal=3)
    buffer = model.replay_buffer
    assert buffer.goal_strategy is GoalStrategy.parse(strategy)
    # The parent's attribute names the rule it relabels with: SB3's member for ``final``, ours for ``next``.
    parent = {"next": GoalStrategy.NEXT, "final": GoalSelectionStrategy.FINAL}[strategy]
    assert buffer.goal_selection_strategy is parent
    state = buffer.__getstate__()
    state["goal_selection_strategy"] = state.pop("goal_strategy")  # the 0.3.0 layout
    # 0.3.0's (and 0.4.0's development versions') spaces: the windows in the parent's attribute, the steps beside.
    state["step_space"], state["observation_space"] = state["observation_space"], state.pop("window_space")
    old = pickle.loads(pickle.dumps(state))
    loaded = ContextHerReplayBuffer.__new__(ContextHerReplayBuffer)
    loaded.__setstate__(old)
    loaded.set_env(env)
    assert loaded.goal_strategy is buffer.goal_strategy and loaded.goal_selection_strategy is buffer.goal_selection_strategy
    expected, got = sample(buffer, 64, seed=3), sample(loaded, 64, seed=3)
    for key in ("rewards", "dones", "actions"):
        np.testing.assert_array_equal(got[key], expected[key])
    for part in ("obs", "next_obs"):
        for key in expected[part]:
            np.testing.assert_array_equal(got[part][key], expected[part][key])


def test_the_parents_attributes_mean_what_sb3_means_by_them() -> None:
    """observation_space is what the storage holds (one step); the windows are the buffer's window_space."""
    model, _ = fill(3, 2, goal_selection_strategy="future")
    buffer = model.replay_buffer
    assert buffer.window_space == model.observation_space
    assert buffer.observation_space["observation"].shape == model.observation_space["observation"].shape[1:]
    assert buffer.observation_space["desired_goal"].shape == model.observation_space["desired_goal"].shape[1:]
    for key, shape in buffer.obs_shape.items():  # SB3's storage, allocated from its observation_space
        assert buffer.observations[key].shape[2:] == shape == buffer.observation_space[key].shape
    assert buffer.goal_selection_strategy is GoalSelectionStrategy.FUTURE and buffer.goal_strategy is GoalStrategy.FUTURE
    restored = pickle.loads(pickle.dumps(buffer))
    assert restored.observation_space == buffer.observation_space and restored.window_space == buffer.window_space
