"""The writes into rl_zoo3 (sb3_conther.zoo.patches): each still fits rl_zoo3, and trial reloads keep the variant."""

from __future__ import annotations

import csv
import inspect
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import rl_zoo3.exp_manager
import rl_zoo3.hyperparams_opt
import rl_zoo3.train
import rl_zoo3.utils
from stable_baselines3.common.vec_env import DummyVecEnv

import conther_envs  # noqa: F401
from sb3_conther import CONTHER, ContextHerReplayBuffer, ContextWindowWrapper
from sb3_conther.core.wrappers import window_len_of
from sb3_conther.zoo import ContextExperimentManager, register, sample_context_params
from sb3_conther.zoo import patches as zoo_patches

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.mark.parametrize("patch", zoo_patches.PATCHES, ids=lambda p: p.name)
def test_patch_still_fits_rl_zoo3(patch: zoo_patches.ZooPatch) -> None:
    """The rl_zoo3 code each patch stands in for is still there (the check fails naming the patch otherwise)."""
    register()
    patch.check()


def test_patches_are_installed_once() -> None:
    register()
    register()
    assert rl_zoo3.utils.ALGOS["conther"] is CONTHER
    assert rl_zoo3.train.ExperimentManager is ContextExperimentManager
    for algo in zoo_patches.CONTEXT_ALGOS:
        entry = rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER[algo]
        assert isinstance(entry, zoo_patches.ContextSampler)
        assert not isinstance(entry.fallback, zoo_patches.ContextSampler)  # not wrapped twice
    # Outside a context trial every entry is rl_zoo3's own sampler.
    assert rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER["conther"].fallback is rl_zoo3.hyperparams_opt.sample_td3_params


def test_a_check_names_the_patch_when_rl_zoo3_moves(monkeypatch: pytest.MonkeyPatch) -> None:
    register()
    monkeypatch.delattr(rl_zoo3.train, "ExperimentManager")
    (patch,) = [p for p in zoo_patches.PATCHES if p.name == "experiment_manager"]
    with pytest.raises(AssertionError, match=r"rl_zoo3\.train\.ExperimentManager is gone.*'experiment_manager'"):
        patch.check()


def test_overridden_methods_keep_rl_zoo3s_signatures() -> None:
    """ContextExperimentManager overrides these ExperimentManager methods (some private): same parameters."""
    base, ours = rl_zoo3.exp_manager.ExperimentManager, ContextExperimentManager
    for name in ("read_hyperparameters", "load_trial", "_preprocess_hyperparams", "learn", "save_trained_model", "objective"):
        assert name in vars(base), f"rl_zoo3's ExperimentManager has no {name} any more; ContextExperimentManager overrides it"
        assert list(inspect.signature(getattr(base, name)).parameters) == list(
            inspect.signature(getattr(ours, name)).parameters
        ), name
    # A whole run's checkpoints go in save_trained_model, which rl_zoo3's train calls after learn.
    train = inspect.getsource(rl_zoo3.train.train)
    assert 0 < train.index("exp_manager.learn(model)") < train.index("exp_manager.save_trained_model(model)")
    # _preprocess_hyperparams resolves replay_buffer_class itself because rl_zoo3 evals the string (exp_manager.py:480).
    source = inspect.getsource(base._preprocess_hyperparams)
    assert '"replay_buffer_class"' in source and "eval(hyperparams[kwargs_key])" in source


def test_sampler_outside_a_context_trial_is_rl_zoo3s() -> None:
    register()
    trial = optuna.trial.FixedTrial({"x": 1})
    sentinel = {"from": "fallback"}
    sampler = zoo_patches.ContextSampler(lambda *args: sentinel)
    assert sampler(trial, 2, 1, {}) is sentinel
    with zoo_patches.sampling_with(lambda t: {"from": "context"}):
        assert sampler(trial, 2, 1, {}) == {"from": "context"}
    assert sampler(trial, 2, 1, {}) is sentinel


def test_a_tuned_trial_reloads_with_the_variants_settings(tmp_path: Path) -> None:
    """--trial-id: the trial's transformer, window and HER values; the YAML's concat_last_step and buffer kept."""
    storage = str(tmp_path / "study.log")
    study = optuna.create_study(
        study_name="reach",
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage)),  # type: ignore[attr-defined]
        direction="maximize",
    )
    chosen = {"d_model": 32, "n_heads": 2, "n_layers": 1, "ff_dim": 64, "head": "small", "context_len": 2}
    chosen |= {"n_sampled_goal": 3, "goal_selection_strategy": "future", "action_l2": 0.1}
    chosen |= {"batch_size_pow": 6, "one_minus_gamma": 0.05}
    # Trial 0 differs; rl_zoo3 2.9.2 skips a reload of trial 0 (`if ... and self.trial_id:`), so reload trial 1.
    study.enqueue_trial({**chosen, "context_len": 4, "d_model": 64})
    study.enqueue_trial(chosen)
    study.optimize(lambda trial: len(sample_context_params(trial, "conther", True, True)), n_trials=2)
    assert study.trials[1].params["context_len"] == 2

    logs = tmp_path / "logs"
    command = [sys.executable, str(ROOT / "zoo_plugin.py"), "train", "--algo", "conther", "--env", "UR3Reach-v0"]
    command += ["-conf", str(ROOT / "hyperparams" / "conther_v1.yml"), "-n", "60", "-f", str(logs), "--eval-freq", "-1"]
    command += ["--storage", storage, "--study-name", "reach", "--trial-id", "1", "--hyperparams", "buffer_size:1000"]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]

    env = DummyVecEnv([lambda: ContextWindowWrapper(gym.make("UR3Reach-v0"), context_len=2)])
    model = CONTHER.load(logs / "conther" / "UR3Reach-v0_1" / "UR3Reach-v0.zip", env=env, buffer_size=10)
    assert window_len_of(model.observation_space) == 3  # the trial's context_len=2, on the env wrapper
    kwargs = model.policy_kwargs
    assert (kwargs["d_model"], kwargs["n_heads"], kwargs["n_layers"], kwargs["ff_dim"]) == (32, 2, 1, 64)
    assert kwargs["net_arch"] == [64, 64, 64]  # "small"
    assert kwargs["concat_last_step"] is True  # the YAML's (CONTHER-v1), not dropped by the trial's policy_kwargs
    assert isinstance(model.replay_buffer, ContextHerReplayBuffer)
    assert model.replay_buffer.n_sampled_goal == 3
    assert (model.action_l2, model.batch_size, model.gamma) == (0.1, 64, pytest.approx(0.95))
    action, _ = model.predict(env.reset(), deterministic=True)
    assert action.shape == (1, 6) and np.all(np.abs(action) <= 1)


def test_tensorboard_through_the_zoo_holds_the_epoch_metrics(tmp_path: Path) -> None:
    """`--tensorboard-log`: a run named CONTHER_1 whose event file has the epoch metrics, equal to epochs.csv."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    callback = "callback:[{'sb3_conther.protocol.callbacks.EpochEvalCallback': dict(episodes_per_epoch=1, n_eval_episodes=1)}]"
    policy = "policy_kwargs:dict(concat_last_step=True, d_model=16, ff_dim=16, net_arch=[16])"
    logs, board = tmp_path / "logs", tmp_path / "tb"
    command = [sys.executable, str(ROOT / "zoo_plugin.py"), "train", "--algo", "conther", "--env", "UR3Reach-v0"]
    command += ["-conf", str(ROOT / "hyperparams" / "conther_v1.yml"), "-n", "100", "-f", str(logs), "--eval-freq", "-1"]
    command += ["-tb", str(board), "--seed", "0", "--hyperparams", "buffer_size:1000", "learning_starts:20"]
    command += ["gradient_steps:2", "batch_size:16", policy, callback]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert [p.name for p in (board / "UR3Reach-v0").iterdir()] == ["CONTHER_1"]
    events = EventAccumulator(str(board / "UR3Reach-v0" / "CONTHER_1"))
    events.Reload()
    with open(logs / "conther" / "UR3Reach-v0_1" / "epochs.csv", newline="") as file:
        epochs = list(csv.DictReader(file))
    assert [int(row["epoch"]) for row in epochs] == [1, 2]
    for name in ("success_rate", "final_success_rate", "mean_reward", "actor_loss", "critic_loss"):
        scalars = events.Scalars(f"epoch/{name}")
        assert [s.step for s in scalars] == [int(row["timesteps"]) for row in epochs] == [50, 100], name
        assert [s.value for s in scalars] == pytest.approx([float(row[name]) for row in epochs], rel=1e-6), name
    # The actor loss's two terms, per epoch: loss = penalty - Q term (float32 in the event file).
    penalty, q_term = events.Scalars("epoch/actor_penalty"), events.Scalars("epoch/actor_q")
    losses = events.Scalars("epoch/actor_loss")
    assert len(penalty) == len(q_term) == 2
    for p, q, loss in zip(penalty, q_term, losses, strict=True):
        assert p.value >= 0 and loss.value == pytest.approx(p.value - q.value, abs=1e-4)


def test_enjoy_and_record_video_load_conther_with_a_buffer_of_one_row(tmp_path: Path) -> None:
    env = ContextWindowWrapper(gym.make("UR3Reach-v0"), context_len=2)
    trained = CONTHER(
        "ContextTransformerPolicy",
        env,
        replay_buffer_class=ContextHerReplayBuffer,
        policy_kwargs=dict(d_model=16, n_heads=2, n_layers=1, ff_dim=16, net_arch=[16]),
        buffer_size=5_000,
        learning_starts=50,
        seed=0,
    )
    trained.learn(60)
    trained.save(tmp_path / "model.zip")
    register("train")
    assert rl_zoo3.utils.ALGOS["conther"] is CONTHER  # train (and --trained-agent) keep the buffer
    for command in ("enjoy", "record_video"):
        register(command)
        playing = rl_zoo3.utils.ALGOS["conther"]
        assert playing is not CONTHER and issubclass(playing, CONTHER)
        model = playing.load(tmp_path / "model.zip", env=env)
        assert model.buffer_size == 1 and model.replay_buffer.buffer_size == 1
        assert playing.load(tmp_path / "model.zip", env=env, buffer_size=7).buffer_size == 7  # a caller's value wins
        obs, _ = env.reset(seed=4)
        for _ in range(5):
            action, _ = model.predict(obs, deterministic=True)
            np.testing.assert_array_equal(action, trained.predict(obs, deterministic=True)[0])
            obs, *_ = env.step(action)
    register()
    assert rl_zoo3.utils.ALGOS["conther"] is CONTHER
    assert CONTHER.load(tmp_path / "model.zip", env=env).buffer_size == 5_000
