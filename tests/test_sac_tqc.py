"""The context policy for SAC and TQC: shapes, separate encoders, training, save/load, RL Zoo, errors."""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
import torch as th
from sb3_contrib import TQC
from stable_baselines3 import SAC, TD3, HerReplayBuffer
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_conther import (
    ContextHerReplayBuffer,
    ContextWindowWrapper,
    EpochEvalCallback,
    TransformerSACPolicy,
    TransformerTQCPolicy,
)
from sb3_conther.core.buffers import check_replay_buffer
from sb3_conther.core.layers import ContextTransformerExtractor
from sb3_conther.core.policies import ContextCritic
from tests import reference_layers as ref
from tests.goal_envs import HiddenVelocityPointEnv

ROOT = pathlib.Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
SMALL: dict[str, Any] = dict(d_model=16, n_heads=2, n_layers=1, ff_dim=32, net_arch=[32, 32])
FAST: dict[str, Any] = dict(learning_starts=50, batch_size=32, buffer_size=2_000, seed=0, device="cpu")
ALGOS: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "tqc": TQC}
OBS_DIM, GOAL_DIM, ACTION_DIM = 2, 2, 2  # HiddenVelocityPointEnv's


def make_env(context_len: int | None = 3) -> HiddenVelocityPointEnv | ContextWindowWrapper:
    env = HiddenVelocityPointEnv()
    return env if context_len is None else ContextWindowWrapper(env, context_len)


#: The per-module reference policies (``tests.reference_layers``), one module per critic.
REFERENCE: dict[str, type] = {"sac": ref.PerCriticSACPolicy, "tqc": ref.PerCriticTQCPolicy}


def make_model(
    algo: str,
    context_len: int | None = 3,
    policy_kwargs: dict[str, Any] | None = None,
    reference: bool = False,
    **kwargs: Any,
) -> Any:
    """The package's context policy, or with ``reference`` the per-module one."""
    kwargs = {"replay_buffer_class": ContextHerReplayBuffer, **FAST, **kwargs}
    policy = REFERENCE[algo] if reference else "ContextTransformerPolicy"
    return ALGOS[algo](policy, make_env(context_len), policy_kwargs={**SMALL, **(policy_kwargs or {})}, **kwargs)


def window_batch(context_len: int | None, size: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Observations reached by random actions, so that windows hold real motion."""
    env = make_env(context_len)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(size):
        obs, *_ = env.step(rng.uniform(-1, 1, ACTION_DIM))
        rows.append(obs)
    return {key: np.stack([row[key] for row in rows]) for key in rows[0]}


def as_tensors(obs: dict[str, np.ndarray]) -> dict[str, th.Tensor]:
    return {key: th.as_tensor(value) for key, value in obs.items()}


def critic_rows(critic: ContextCritic) -> list[dict[str, th.Tensor]]:
    """Each critic network's parameters, named as in the per-critic layout with the index as ``*``, for either."""
    rows = ref.critic_rows(critic)
    return [{re.sub(r"^(features_extractors\.|qf)\d+", r"\1*", name): param for name, param in row.items()} for row in rows]


def test_aliases_name_the_context_policies() -> None:
    assert SAC.policy_aliases["ContextTransformerPolicy"] is TransformerSACPolicy
    assert TQC.policy_aliases["ContextTransformerPolicy"] is TransformerTQCPolicy


@pytest.mark.parametrize("algo", list(ALGOS))
@pytest.mark.parametrize(("context_len", "concat_last_step"), [(3, True), (3, False), (None, True), (0, False)])
def test_shapes(algo: str, context_len: int | None, concat_last_step: bool) -> None:
    model = make_model(algo, context_len, {"concat_last_step": concat_last_step, "n_critics": 3})
    policy = model.policy
    window = 1 if context_len is None else context_len + 1
    extractor = policy.actor.features_extractor
    assert isinstance(extractor, ContextTransformerExtractor)
    assert extractor.window_len == window and extractor.settings == policy.settings
    assert extractor.features_dim == 16 + (OBS_DIM + GOAL_DIM if concat_last_step else 0)
    obs = as_tensors(window_batch(context_len, 5))
    assert obs["observation"].shape == ((5, window, OBS_DIM) if context_len is not None else (5, OBS_DIM))
    actions, log_prob = policy.actor.action_log_prob(obs)
    assert actions.shape == (5, ACTION_DIM) and log_prob.shape == (5,)
    assert actions.abs().max() < 1  # squashed
    q = policy.critic(obs, actions)
    if algo == "tqc":
        assert q.shape == (5, 3, 25)  # (batch, n_critics, n_quantiles)
        assert policy.critic.quantiles_total == 75
    else:
        assert len(q) == 3 and all(value.shape == (5, 1) for value in q)


@pytest.mark.parametrize("algo", list(ALGOS))
@pytest.mark.parametrize("reference", [False, True], ids=["stacked", "reference"])
def test_every_network_has_its_own_encoder(algo: str, reference: bool) -> None:
    policy = make_model(algo, 3, reference=reference).policy
    critic, target = policy.critic, policy.critic_target
    assert type(critic) is (ref.PerCriticContextCritic if reference else ContextCritic)
    for module in (critic, target):
        assert module.features_extractor is None  # nothing shared, not even with the actor
    # No tensor is shared: actor, critic and target own distinct storage.
    pointers = [p.data_ptr() for module in (policy.actor, critic, target) for p in module.parameters()]
    assert len(pointers) == len(set(pointers))
    rows, target_rows = critic_rows(critic), critic_rows(target)
    assert len(rows) == 2
    # Distinct draws per network, the target a copy of the critic.
    for name in rows[0]:
        # LayerNorms start at (1, 0) in every network; every other tensor is drawn.
        assert not th.equal(rows[0][name], rows[1][name]) or ".norm_" in name, name
    for row, target_row in zip(rows, target_rows, strict=True):
        for name, value in row.items():
            th.testing.assert_close(target_row[name], value, rtol=0, atol=0)
    assert not target.training and critic.training


@pytest.mark.parametrize("algo", list(ALGOS))
def test_batched_critic_is_the_plain_one(algo: str) -> None:
    """The same seed builds the same critics as the per-module reference, and they give the same values."""
    plain = make_model(algo, 3, reference=True).policy
    batched = make_model(algo, 3).policy
    obs = as_tensors(window_batch(3, 8))
    actions = th.rand(8, ACTION_DIM) * 2 - 1
    q_plain, q_batched = plain.critic(obs, actions), batched.critic(obs, actions)
    if algo == "tqc":
        th.testing.assert_close(q_batched, q_plain)
    else:
        for a, b in zip(q_batched, q_plain, strict=True):
            th.testing.assert_close(a, b)
    # The actor's encoder, a stack of one, computes the reference's numbers bit for bit.
    assert th.equal(batched.actor(obs, deterministic=True), plain.actor(obs, deterministic=True))


@pytest.mark.parametrize("algo", list(ALGOS))
def test_training_with_context_her(algo: str) -> None:
    model = make_model(algo, 3, train_freq=(1, "episode"), gradient_steps=5, tau=0.1)
    before = {key: value.clone() for key, value in model.policy.state_dict().items()}
    model.learn(300)
    buffer = model.replay_buffer
    assert isinstance(buffer, ContextHerReplayBuffer)
    # Ten 30-step episodes; each one that ends after learning_starts (t = 60, ..., 300) trains 5 steps.
    assert buffer.pos == 300 and model._n_updates == 5 * 9
    sample = buffer.sample(16)
    assert sample.observations["observation"].shape == (16, 4, OBS_DIM)
    assert sample.observations["desired_goal"].shape == (16, 4, GOAL_DIM)
    after = model.policy.state_dict()
    for prefix in ("actor.", "critic.", "critic_target."):
        changed = [key for key in after if key.startswith(prefix) and not th.equal(after[key], before[key])]
        assert changed, prefix
    # Polyak: the target moved towards the critic, and is not the critic.
    critic_keys = [key for key in after if key.startswith("critic.")]
    assert any(not th.equal(after[key], after["critic_target." + key[len("critic.") :]]) for key in critic_keys)


@pytest.mark.parametrize("algo", list(ALGOS))
def test_save_and_load_in_a_fresh_process(algo: str, tmp_path: pathlib.Path) -> None:
    # 0.3.0's batched_critics=False, which a zip's policy_kwargs keep: accepted (and ignored) on both sides.
    with pytest.warns(DeprecationWarning, match="batched_critics is ignored"):
        model = make_model(algo, 3, {"gated": True, "concat_last_step": False, "batched_critics": False})
    model.learn(120)
    model.save(tmp_path / "model.zip")
    obs = window_batch(3, 20, seed=1)
    np.savez(tmp_path / "obs.npz", **obs)
    actions, _ = model.predict(obs, deterministic=True)
    module, name = ("sb3_contrib", "TQC") if algo == "tqc" else ("stable_baselines3", "SAC")
    script = f"""
import numpy as np
import sb3_conther
from {module} import {name}
from sb3_conther.core.wrappers import ContextWindowWrapper
from tests import reference_layers as ref
from tests.goal_envs import HiddenVelocityPointEnv
model = {name}.load({str(tmp_path / "model.zip")!r}, env=ContextWindowWrapper(HiddenVelocityPointEnv(), 3), device="cpu")
policy = model.policy
assert type(policy).__name__ == {type(model.policy).__name__!r}
assert policy.settings.gated and not policy.settings.concat_last_step and not hasattr(policy, "batched_critics")
assert type(model.replay_buffer).__name__ == "ContextHerReplayBuffer"
obs = dict(np.load({str(tmp_path / "obs.npz")!r}))
np.save({str(tmp_path / "actions.npy")!r}, model.predict(obs, deterministic=True)[0])
"""
    subprocess.run([sys.executable, "-c", script], check=True, cwd=ROOT, env=ENV)
    np.testing.assert_array_equal(np.load(tmp_path / "actions.npy"), actions)


def test_zoo_train_then_enjoy_tqc(tmp_path: pathlib.Path) -> None:
    def zoo(*args: str) -> str:
        command = [sys.executable, str(ROOT / "zoo_plugin.py"), *args]
        result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=600, cwd=ROOT)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
        return result.stdout

    conf = str(ROOT / "hyperparams" / "tqc_context.yml")
    small = ["batch_size:32", "gradient_steps:2", "policy_kwargs:dict(d_model=16, ff_dim=32, net_arch=[32, 32])"]
    zoo(
        "train",
        "--algo",
        "tqc",
        "--env",
        "UR3Reach-v0",
        "--conf-file",
        conf,
        "-n",
        "150",
        "-f",
        str(tmp_path),
        "--seed",
        "1",
        "--hyperparams",
        *small,
    )
    saved = tmp_path / "tqc" / "UR3Reach-v0_1" / "UR3Reach-v0.zip"
    assert saved.is_file()
    model = TQC.load(saved, custom_objects={"replay_buffer_class": None, "replay_buffer_kwargs": {}}, device="cpu")
    assert isinstance(model.policy, TransformerTQCPolicy)
    assert model.policy.settings.d_model == 16 and model.observation_space["observation"].shape[0] == 7  # K = 6
    out = zoo("enjoy", "--algo", "tqc", "--env", "UR3Reach-v0", "-f", str(tmp_path), "-n", "60", "--no-render")
    assert "Episode Length 50" in out and "Success rate" in out


def test_optuna_samples_the_context_for_tqc(tmp_path: pathlib.Path) -> None:
    """rl_zoo3's -optimize with --algo tqc goes through the context sampler (transformer, window, relabelling)."""
    command = [sys.executable, str(ROOT / "zoo_plugin.py"), "train", "--algo", "tqc", "--env", "UR3Reach-v0", "-optimize"]
    command += ["-conf", str(ROOT / "hyperparams" / "tqc_context.yml"), "--n-trials", "1", "-n", "150", "--eval-episodes", "1"]
    command += ["--n-evaluations", "1", "--no-optim-plots", "-f", str(tmp_path), "--seed", "0"]
    command += ["--hyperparams", "buffer_size:500", "gradient_steps:2"]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    params = result.stdout.split("Params:", 1)[1].split("User Attributes", 1)[0]
    for name in ("d_model", "n_heads", "context_len", "n_sampled_goal", "learning_rate"):
        assert f"    {name}: " in params, params


@pytest.mark.parametrize("algo", list(ALGOS))
def test_clear_errors(algo: str) -> None:
    with pytest.raises(ValueError, match="share_features_extractor=False"):
        make_model(algo, 3, {"share_features_extractor": True})
    with pytest.raises(ValueError, match="use_sde=False"):
        make_model(algo, 3, use_sde=True)
    with pytest.raises(
        TypeError, match=r"unknown keyword\(s\) in policy_kwargs: 'n_head' \(did you mean 'n_heads', a transformer"
    ):
        make_model(algo, 3, {"n_head": 4})
    with pytest.raises(ValueError, match="multiple of n_heads"):
        make_model(algo, 3, {"d_model": 16, "n_heads": 3})
    # A misspelt argument of the upstream policy is named with it, not taken for a transformer setting.
    upstream = {"conther": "TD3Policy", "td3": "TD3Policy", "sac": "SACPolicy", "tqc": "TQCPolicy"}[algo]
    with pytest.raises(
        TypeError, match=rf"'n_critic' \(did you mean 'n_critics', an argument of {upstream}\?\).*{upstream} takes"
    ):
        make_model(algo, 3, {"n_critic": 3})


@pytest.mark.parametrize("algo", list(ALGOS))
def test_yaml_entries_build_models(algo: str) -> None:
    """Every entry resolves as rl_zoo3 resolves it; each UR3 one builds a model (tiny nets) on its windowed env."""
    import gymnasium as gym
    import rl_zoo3.exp_manager as exp_manager
    import yaml
    from rl_zoo3.utils import get_callback_list, get_wrapper_class
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_conther.protocol.callbacks import EpochEvalCallback
    from sb3_conther.zoo import _resolve_buffer_class, register

    register()
    with open(ROOT / "hyperparams" / f"{algo}_context.yml") as file:
        config = yaml.load(file, Loader=yaml.UnsafeLoader)
    assert set(config) == {"UR3Reach-v0", "UR3Sinusoid-v0", "UR3Circle-v0", "UR3Spiral-v0", "FetchReach-v4"}
    for env_id, params in config.items():
        assert params["policy"] == "ContextTransformerPolicy" and "use_sde" not in params
        kwargs = {key: eval(params[key], vars(exp_manager)) for key in ("policy_kwargs", "replay_buffer_kwargs")}
        # A dotted path, resolved as ContextExperimentManager resolves it.
        assert params["replay_buffer_class"] == "sb3_conther.ContextHerReplayBuffer"
        kwargs["replay_buffer_class"] = _resolve_buffer_class(params["replay_buffer_class"])
        assert (
            kwargs["replay_buffer_class"] is ContextHerReplayBuffer and kwargs["replay_buffer_kwargs"]["n_sampled_goal"] == 4
        )
        wrapper = get_wrapper_class(params)
        assert wrapper is not None
        if env_id.startswith("Fetch"):
            continue  # gymnasium-robotics' Fetch models need mujoco < 3.12
        steps = gym.spec(env_id).max_episode_steps
        assert steps is not None and params["gamma"] == pytest.approx(1 - 1 / steps)
        assert (params["train_freq"], params["gradient_steps"]) == ([1, "episode"], 40)
        assert [type(c) for c in get_callback_list(params)] == [EpochEvalCallback]
        env = wrapper(gym.make(env_id, **params.get("env_kwargs", {})))
        assert isinstance(env, ContextWindowWrapper) and env.context_len == 6
        model = ALGOS[algo](
            params["policy"],
            DummyVecEnv([lambda env=env: env]),
            buffer_size=100,
            ent_coef=params["ent_coef"],
            policy_kwargs={**kwargs["policy_kwargs"], "d_model": 16, "ff_dim": 16, "net_arch": [16]},
            replay_buffer_class=kwargs["replay_buffer_class"],
            replay_buffer_kwargs=kwargs["replay_buffer_kwargs"],
        )
        assert model.policy.settings.concat_last_step


@pytest.mark.parametrize("algo_class", [SAC, TQC, TD3], ids=["sac", "tqc", "td3"])
def test_windowed_space_with_plain_her_buffer_is_refused_before_training(algo_class: type[BaseAlgorithm], tmp_path) -> None:
    # Without the check this fails only at the first gradient step, inside HerReplayBuffer.sample
    # ("Tensors must have same number of dimensions: got 3 and 2"). SB3's algorithms build their policy
    # with no look at the buffer, so the refusal comes when training starts, before any env step.
    kwargs: dict[str, Any] = dict(FAST, replay_buffer_class=HerReplayBuffer)
    refused = r"desired_goal \(4, 2\).*HerReplayBuffer cannot relabel: use sb3_conther\.ContextHerReplayBuffer"
    model = algo_class("ContextTransformerPolicy", make_env(3), policy_kwargs=dict(SMALL), **kwargs)
    with pytest.raises(ValueError, match=refused):
        check_replay_buffer(model)
    callback = EpochEvalCallback(
        episodes_per_epoch=1, n_eval_episodes=1, log_path=str(tmp_path), eval_env=make_env(3), verbose=0
    )
    with pytest.raises(ValueError, match=refused):
        model.learn(80, callback=callback)
    assert model.num_timesteps == 0 and model.replay_buffer.size() == 0
    # Without a window the plain buffer is right, and trains (the same policy, a window of one).
    model = algo_class("ContextTransformerPolicy", make_env(None), policy_kwargs=dict(SMALL), **kwargs)
    model.learn(80)
    assert type(model.replay_buffer) is HerReplayBuffer and model.replay_buffer.size() == 80


@pytest.mark.parametrize("algo", list(ALGOS))
@pytest.mark.parametrize("reference", [False, True], ids=["stacked", "reference"])
def test_the_actor_loss_reads_the_critics_without_encoder_gradients(algo: str, reference: bool) -> None:
    """SAC's and TQC's actor loss calls critic.forward: the encoders are skipped in backward, the training is unchanged."""
    models = []
    for detach in (True, False):
        model = make_model(algo, 3, reference=reference, train_freq=(1, "episode"))
        model.policy.critic.detach_encoders_for_actor = detach
        model.learn(120)  # 4 episodes, each trained after the second
        models.append(model)
    detached, upstream = (model.policy.state_dict() for model in models)
    assert models[0]._n_updates == models[1]._n_updates > 0
    for key in upstream:  # every parameter, actor and critics alike, bit for bit
        assert th.equal(detached[key], upstream[key]), key
    # One actor-loss read: the heads get their (discarded) gradients, the encoders none.
    critic = models[0].policy.critic
    obs = as_tensors(window_batch(3, 8))
    actions = th.zeros(8, ACTION_DIM, requires_grad=True)
    critic.zero_grad(set_to_none=True)
    out = critic(obs, actions)
    values = out if isinstance(out, th.Tensor) else th.cat(out, dim=1)
    values.sum().backward()
    assert actions.grad is not None and actions.grad.abs().sum() > 0
    encoder_grads = [p.grad for name, p in critic.named_parameters() if "encoder" in name or "features_extractors" in name]
    head_grads = [
        p.grad for name, p in critic.named_parameters() if "encoder" not in name and "features_extractors" not in name
    ]
    assert encoder_grads and all(grad is None for grad in encoder_grads)
    assert head_grads and all(grad is not None for grad in head_grads)
    # The critic loss (buffer actions, no gradient on them) still trains the encoders.
    critic.zero_grad(set_to_none=True)
    out = critic(obs, th.zeros(8, ACTION_DIM))
    (out if isinstance(out, th.Tensor) else th.cat(out, dim=1)).sum().backward()
    assert all(p.grad is not None for p in critic.parameters())
