"""EpochEvalCallback's validation env: the same observations the policy trains on."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

import conther_envs  # noqa: F401
from sb3_conther import CONTHER, ContextHerReplayBuffer, ContextWindowWrapper
from sb3_conther.protocol.callbacks import EpochEvalCallback

SMALL = dict(d_model=16, n_heads=2, n_layers=1, ff_dim=32, net_arch=[32, 32])


def _model(train: VecEnv, **kwargs: Any) -> CONTHER:
    """A small CONTHER on ``train`` (a window of 2 over UR3Reach), seeded; ``kwargs`` on top."""
    settings: dict[str, Any] = dict(policy_kwargs=SMALL, learning_starts=50, batch_size=32, buffer_size=1_000, seed=0)
    return CONTHER("ContextTransformerPolicy", train, replay_buffer_class=ContextHerReplayBuffer, **{**settings, **kwargs})


def test_validation_goes_through_the_training_envs_normalisation() -> None:
    # rl_zoo3's `normalize: true` (its FetchReach TQC settings): the policy reads VecNormalize's output.
    train = VecNormalize(DummyVecEnv([lambda: ContextWindowWrapper(Monitor(gym.make("UR3Reach-v0")), 2)]), gamma=0.95)
    model = _model(train)
    callback = EpochEvalCallback(episodes_per_epoch=2, n_eval_episodes=1)
    model.learn(100, callback=callback)
    assert len(callback.history) == 1
    evaluation = callback.eval_env
    assert isinstance(evaluation, VecNormalize)
    assert not evaluation.training and not evaluation.norm_reward  # validation neither updates statistics nor scales rewards
    for key in ("observation", "desired_goal", "achieved_goal"):
        np.testing.assert_array_equal(evaluation.obs_rms[key].mean, train.obs_rms[key].mean)
        np.testing.assert_array_equal(evaluation.obs_rms[key].var, train.obs_rms[key].var)
    # What the policy is shown at validation is the training env's normalisation of the raw window.
    shown = evaluation.reset()
    raw = evaluation.get_original_obs()
    expected = train.normalize_obs(raw)
    for key in shown:
        np.testing.assert_allclose(shown[key], expected[key], rtol=1e-6)
    assert not np.allclose(shown["observation"], raw["observation"])
    # The training env goes on learning its statistics; the next validation copies them again.
    train.obs_rms["observation"].mean += 1.0
    callback.validate()
    np.testing.assert_array_equal(evaluation.obs_rms["observation"].mean, train.obs_rms["observation"].mean)


def test_validation_without_normalisation_is_a_plain_vec_env() -> None:
    train = DummyVecEnv([lambda: ContextWindowWrapper(Monitor(gym.make("UR3Reach-v0")), 2)])
    model = _model(train)
    callback = EpochEvalCallback(episodes_per_epoch=2, n_eval_episodes=1)
    model.learn(100, callback=callback)
    assert type(callback.eval_env) is DummyVecEnv and len(callback.history) == 1


def test_validation_keeps_the_training_windows_past_actions_and_env_settings() -> None:
    make = lambda: ContextWindowWrapper(Monitor(gym.make("UR3Reach-v0", action_delay=2)), 2, past_actions=True)  # noqa: E731
    model = _model(DummyVecEnv([make]))
    callback = EpochEvalCallback(episodes_per_epoch=2, n_eval_episodes=1)
    model.learn(100, callback=callback)
    assert len(callback.history) == 1
    assert callback.eval_env.observation_space == model.observation_space
    assert callback.eval_env.get_attr("past_actions") == [True]
    assert callback.eval_env.get_attr("action_delay") == [2]


def _normalised_run(checkpoints, steps: int, keep: bool = False) -> tuple[CONTHER, EpochEvalCallback]:
    train = VecNormalize(DummyVecEnv([lambda: ContextWindowWrapper(Monitor(gym.make("UR3Reach-v0")), 2)]), gamma=0.95)
    model = _model(train, train_freq=(1, "episode"), gradient_steps=4)
    callback = EpochEvalCallback(
        episodes_per_epoch=2, n_eval_episodes=1, checkpoint_dir=str(checkpoints), keep_checkpoints=keep
    )
    model.learn(steps, callback=callback)
    return model, callback


def test_a_normalised_run_resumes_with_its_statistics(tmp_path, capsys) -> None:
    # SB3's VecNormalize drops the env it wraps when pickled: the checkpoint keeps every layer.
    reference, ref_callback = _normalised_run(tmp_path / "reference", 200)
    _normalised_run(tmp_path / "resumed", 100, keep=True)  # stops after epoch 1, as if killed there
    resumed, callback = _normalised_run(tmp_path / "resumed", 200)  # a new process would do the same
    assert callback.epoch == 2 and resumed.num_timesteps == 200
    assert "resuming from the end of epoch 1" in capsys.readouterr().out
    env = resumed.get_env()
    assert isinstance(env, VecNormalize) and isinstance(env.venv, DummyVecEnv) and env.training
    assert resumed._vec_normalize_env is env  # the buffer's samples are normalised by the restored statistics
    assert isinstance(callback.eval_env, VecNormalize) and callback.eval_env.venv is not None
    ref_env = reference.get_env()
    assert isinstance(ref_env, VecNormalize)
    for key in ("observation", "desired_goal", "achieved_goal"):
        np.testing.assert_allclose(env.obs_rms[key].mean, ref_env.obs_rms[key].mean, rtol=1e-6)
        np.testing.assert_allclose(env.obs_rms[key].var, ref_env.obs_rms[key].var, rtol=1e-6)
    assert len(callback.history) == len(ref_callback.history) == 2
    for got, want in zip(callback.history, ref_callback.history, strict=True):
        assert got.keys() == want.keys()
        for key in got:
            assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-7), key


class _FailsAt(gym.Wrapper):
    """Raises in its ``steps``-th step while ``armed``: a crash in the middle of a run (the checkpoint keeps this wrapper)."""

    armed = True

    def __init__(self, env: gym.Env, steps: int) -> None:
        super().__init__(env)
        self.left = steps

    def step(self, action):
        self.left -= 1
        if self.left == 0 and _FailsAt.armed:
            raise RuntimeError("the simulator broke")
        return self.env.step(action)


def test_a_run_that_crashes_keeps_its_checkpoints(tmp_path, capsys) -> None:
    checkpoints = tmp_path / "checkpoints"

    def run() -> tuple[CONTHER, EpochEvalCallback]:
        def make() -> gym.Env:
            return ContextWindowWrapper(_FailsAt(Monitor(gym.make("UR3Reach-v0")), 150), 2)

        model = _model(DummyVecEnv([make]), train_freq=(1, "episode"), gradient_steps=4)
        callback = EpochEvalCallback(episodes_per_epoch=2, n_eval_episodes=1, checkpoint_dir=str(checkpoints))
        try:  # what rl_zoo3 2.9.2's ExperimentManager.learn does around model.learn
            model.learn(300, callback=[callback])
        finally:
            callback.on_training_end()
        return model, callback

    with pytest.raises(RuntimeError, match="the simulator broke"):
        run()  # in epoch 2, after epoch 1's checkpoint
    assert sorted(path.name for path in checkpoints.iterdir()) == ["epoch_0001"]
    _FailsAt.armed = False  # mended
    try:
        model, callback = run()
    finally:
        _FailsAt.armed = True
    assert "resuming from the end of epoch 1 (100 steps)" in capsys.readouterr().out
    assert model.num_timesteps == 300 and [row["epoch"] for row in callback.history] == [1, 2, 3]
    assert not checkpoints.exists()  # the whole run removes them


class _HoldsALock(gym.Wrapper):
    """An env with an attribute pickle refuses (a lock), as some simulators keep."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        import threading

        self.lock = threading.Lock()


def test_a_run_whose_env_does_not_pickle_goes_on_without_checkpoints(tmp_path) -> None:
    checkpoints = tmp_path / "checkpoints"
    model = _model(
        DummyVecEnv([lambda: ContextWindowWrapper(_HoldsALock(Monitor(gym.make("UR3Reach-v0"))), 2)]),
        train_freq=(1, "episode"),
        gradient_steps=2,
    )
    callback = EpochEvalCallback(
        episodes_per_epoch=2, n_eval_episodes=1, checkpoint_dir=str(checkpoints), keep_checkpoints=True
    )
    with pytest.warns(UserWarning, match=r"no epoch checkpoints from epoch 1 on, the envs do not pickle \(TypeError: .*lock"):
        model.learn(200, callback=callback)
    assert model.num_timesteps == 200 and [row["epoch"] for row in callback.history] == [1, 2]
    assert list(checkpoints.iterdir()) == []  # no half-written epoch_0001.tmp left behind


def test_a_budget_below_one_epoch_is_told_with_how_to_shorten_epochs() -> None:
    train = DummyVecEnv([lambda: ContextWindowWrapper(Monitor(gym.make("UR3Reach-v0")), 2)])
    with pytest.warns(UserWarning, match=r"300 env steps left, fewer than the 50 episodes of 50 steps.*episodes_per_epoch"):
        _model(train).learn(300, callback=EpochEvalCallback(episodes_per_epoch=50, n_eval_episodes=1))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        callback = EpochEvalCallback(episodes_per_epoch=2, n_eval_episodes=1)
        _model(train).learn(100, callback=callback)  # two episodes of 50 steps: one epoch, no warning
    assert len(callback.history) == 1


def _recompute_diagnostics(model: Any, env: VecEnv, episodes: int) -> dict[str, float]:
    """The diagnostics by hand: predict, step, and the critic called directly, over ``episodes`` episodes of ``env``."""
    actions, q_start, returns, distances = [], [], [], []
    obs = env.reset()
    for _ in range(episodes):
        discounted, weight, first = 0.0, 1.0, True
        while True:
            action, _ = model.predict(obs, deterministic=True)
            scaled = model.policy.scale_action(action)  # UR3's box is [-1, 1]: the same numbers
            if first:
                with th.no_grad():
                    tensors, _ = model.policy.obs_to_tensor(obs)
                    q_start.append(float(model.critic(tensors, th.as_tensor(scaled))[0]))
                first = False
            obs, reward, done, info = env.step(action)
            actions.append(scaled[0])
            discounted += weight * float(reward[0])
            weight *= model.gamma
            if done[0]:
                last = info[0]["terminal_observation"]
                distances.append(float(np.linalg.norm(last["achieved_goal"] - last["desired_goal"][-1])))
                returns.append(discounted)
                break
    magnitude = np.abs(np.array(actions))
    return {
        "mean_abs_action": float(magnitude.mean()),
        "saturated_share": float(np.mean(magnitude > 0.95)),
        "q_start": float(np.mean(q_start)),
        "start_return": float(np.mean(returns)),
        "overestimation": float(np.mean(np.subtract(q_start, returns))),
        "final_distance": float(np.mean(distances)),
    }


def _seeded_validation_env(seed: int) -> VecEnv:
    env = DummyVecEnv([lambda: ContextWindowWrapper(Monitor(gym.make("UR3Reach-v0"), info_keywords=("is_success",)), 2)])
    env.seed(seed)
    return env


def test_validation_diagnostics_are_the_actions_critic_and_returns_recomputed_by_hand(tmp_path) -> None:
    train = DummyVecEnv([lambda: ContextWindowWrapper(Monitor(gym.make("UR3Reach-v0")), 2)])
    model = _model(train, gamma=0.9, gradient_steps=5, train_freq=(1, "episode"))
    callback = EpochEvalCallback(episodes_per_epoch=2, n_eval_episodes=2, log_path=str(tmp_path))
    model.learn(200, callback=callback)
    # Every epoch's row carries them, in epochs.csv too.
    header = (tmp_path / "epochs.csv").read_text().splitlines()[0].split(",")
    assert header[-6:] == ["mean_abs_action", "saturated_share", "q_start", "start_return", "overestimation", "final_distance"]
    assert all(np.isfinite(row["q_start"]) and row["final_distance"] > 0 for row in callback.history)
    # The same episodes validated and recomputed: the same seeded goals.
    callback.eval_env = _seeded_validation_env(5)
    measured = callback.validate()
    expected = _recompute_diagnostics(model, _seeded_validation_env(5), episodes=2)
    for key, value in expected.items():
        assert measured[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key
    # A return of -1 every step but where successful: the discounted return is bounded by the geometric sum.
    assert -1 / (1 - 0.9) <= measured["start_return"] <= 0


def test_an_actor_at_its_tanh_bounds_is_all_saturated() -> None:
    train = DummyVecEnv([lambda: ContextWindowWrapper(Monitor(gym.make("UR3Reach-v0")), 2)])
    model = _model(train)
    callback = EpochEvalCallback(episodes_per_epoch=2, n_eval_episodes=1)
    model.learn(100, callback=callback)
    last = model.actor.mu[-2]  # the linear layer before the tanh
    with th.no_grad():
        last.weight.zero_()
        last.bias.copy_(th.tensor([10.0, -10.0, 10.0, -10.0, 10.0, -10.0]))
    measured = callback.validate()
    assert measured["saturated_share"] == 1.0 and measured["mean_abs_action"] == pytest.approx(np.tanh(10.0))
    with th.no_grad():
        last.bias.fill_(0.5)  # tanh(0.5) = 0.46: none saturated
    measured = callback.validate()
    assert measured["saturated_share"] == 0.0 and measured["mean_abs_action"] == pytest.approx(np.tanh(0.5))


def test_an_env_without_goals_validates_with_the_critic_and_no_distance() -> None:
    from stable_baselines3 import TD3

    model = TD3("MlpPolicy", gym.make("Pendulum-v1"), learning_starts=50, policy_kwargs=dict(net_arch=[16]), seed=0)
    evaluation = DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1"))])  # no is_success for the built one to record
    callback = EpochEvalCallback(episodes_per_epoch=1, n_eval_episodes=1, eval_env=evaluation, verbose=0)
    model.learn(200, callback=callback)
    (row,) = callback.history
    assert np.isfinite(row["q_start"]) and np.isfinite(row["mean_abs_action"]) and np.isnan(row["final_distance"])
