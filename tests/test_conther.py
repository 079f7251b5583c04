"""CONTHER: the actor loss against its formula, training runs, save/load, errors, and a slow learning test."""

from __future__ import annotations

import json
import pathlib
import re
import subprocess
import sys
import warnings
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG, TD3, HerReplayBuffer
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.noise import NormalActionNoise

from sb3_conther.conther import CONTHER
from sb3_conther.core.buffers import ContextHerReplayBuffer
from sb3_conther.core.policies import ContextCritic, TransformerTD3Policy, register_policy_aliases
from sb3_conther.core.wrappers import ContextWindowWrapper
from tests.goal_envs import HiddenVelocityPointEnv
from tests.reference_layers import per_critic_layout

ROOT = pathlib.Path(__file__).resolve().parents[1]
SMALL: dict[str, Any] = dict(d_model=16, n_heads=2, n_layers=1, ff_dim=32, net_arch=[32, 32, 32])
FAST: dict[str, Any] = dict(learning_starts=50, batch_size=32, buffer_size=2_000, seed=0, device="cpu")

register_policy_aliases()


def make_env(context_len: int | None = 3) -> HiddenVelocityPointEnv | ContextWindowWrapper:
    env = HiddenVelocityPointEnv()
    return env if context_len is None else ContextWindowWrapper(env, context_len)


def make_model(context_len: int | None = 3, algo: type[BaseAlgorithm] = CONTHER, **kwargs: Any) -> BaseAlgorithm:
    kwargs = {"replay_buffer_class": ContextHerReplayBuffer, "policy_kwargs": SMALL, **FAST, **kwargs}
    return algo("ContextTransformerPolicy", make_env(context_len), **kwargs)


def window_batch(env: HiddenVelocityPointEnv | ContextWindowWrapper, size: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Observations reached by random actions, so that windows hold real motion."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(size):
        obs, *_ = env.step(rng.uniform(-1, 1, 2))
        rows.append(obs)
    return {key: np.stack([row[key] for row in rows]) for key in rows[0]}


@pytest.mark.parametrize("actor_q", ["min", "q1"])
@pytest.mark.parametrize("policy", ["ContextTransformerPolicy", "MultiInputPolicy"])
def test_actor_loss_equals_formula(actor_q: str, policy: str) -> None:
    context_len = 3 if policy == "ContextTransformerPolicy" else None
    kwargs: dict[str, Any] = dict(replay_buffer_class=ContextHerReplayBuffer, **FAST)
    if policy == "ContextTransformerPolicy":
        kwargs["policy_kwargs"] = SMALL
    model = CONTHER(policy, make_env(context_len), action_l2=0.7, actor_q=actor_q, **kwargs)
    obs = {key: th.as_tensor(value) for key, value in window_batch(make_env(context_len), 16).items()}

    loss, penalty, q_term = model.actor_loss(obs)
    model.actor.optimizer.zero_grad()
    loss.backward()
    grads = [p.grad.clone() for p in model.actor.parameters()]

    # Independently: mean_i [alpha * mean_a mu(s_i)_a^2 - min_j Q_j(s_i, mu(s_i))], with full critic passes
    actions = model.actor(obs)
    q_values = th.cat(model.critic(obs, actions), dim=1)
    assert not th.allclose(q_values[:, 0], q_values[:, 1])  # so that min and q1 differ
    chosen = q_values.min(dim=1).values if actor_q == "min" else q_values[:, 0]
    expected = (0.7 * actions.pow(2).mean(dim=1) - chosen).mean()
    th.testing.assert_close(loss, expected)
    th.testing.assert_close(penalty, 0.7 * actions.pow(2).mean())
    th.testing.assert_close(q_term, chosen.mean())
    # Frozen critic encoders change nothing for the actor's gradient
    model.actor.optimizer.zero_grad()
    expected.backward()
    for grad, p in zip(grads, model.actor.parameters(), strict=True):
        th.testing.assert_close(grad, p.grad)


def test_actor_loss_is_td3_with_q1_and_no_penalty() -> None:
    model = make_model(action_l2=0.0, actor_q="q1")
    obs = {key: th.as_tensor(value) for key, value in window_batch(make_env(), 8).items()}
    loss, _, _ = model.actor_loss(obs)
    th.testing.assert_close(loss, -model.critic.q1_forward(obs, model.actor(obs)).mean())


def per_critic_state(model: BaseAlgorithm) -> dict[str, th.Tensor]:
    """A copy of the policy's state with the critics' entries named per Q-value (the per-module reference's layout)."""
    return {name: p.clone() for name, p in per_critic_layout(model.policy.state_dict()).items()}


@pytest.mark.parametrize(
    ("algo", "context_len", "concat_last_step"),
    [(CONTHER, 3, True), (CONTHER, 3, False), (TD3, 3, True), (DDPG, 2, True), (CONTHER, None, True)],
)
def test_trains_with_context_her_buffer(algo: type[BaseAlgorithm], context_len: int | None, concat_last_step: bool) -> None:
    model = make_model(context_len, algo, policy_kwargs={**SMALL, "concat_last_step": concat_last_step})
    assert isinstance(model.policy, TransformerTD3Policy)
    before = per_critic_state(model)
    model.learn(200)
    after = per_critic_state(model)
    n_critics = model.critic.n_critics  # DDPG has one
    assert n_critics == (1 if algo is DDPG else 2)
    encoders = [f"critic.features_extractors.{j}." for j in range(n_critics)]
    for prefix in ("actor.features_extractor.", "actor.mu.", *encoders, "critic.qf0.", "critic_target."):
        assert any(not th.equal(before[name], after[name]) for name in after if name.startswith(prefix)), prefix
    logged = model.logger.name_to_value
    assert np.isfinite(logged["train/critic_loss"]) and np.isfinite(logged["train/actor_loss"])
    if algo is CONTHER:
        th.testing.assert_close(logged["train/actor_loss"], logged["train/actor_l2"] - logged["train/actor_q"])


def test_save_then_load_in_a_fresh_process_gives_the_same_actions(tmp_path: pathlib.Path) -> None:
    model = make_model(
        3, action_l2=0.25, actor_q="q1", target_update="delayed", policy_kwargs={**SMALL, "gated": True, "n_critics": 3}
    )
    model.learn(120)
    model.save(tmp_path / "model.zip")
    obs = window_batch(make_env(3), 20, seed=1)
    np.savez(tmp_path / "obs.npz", **obs)
    actions, _ = model.predict(obs, deterministic=True)
    script = f"""
import numpy as np
from sb3_conther.core.buffers import ContextHerReplayBuffer
from sb3_conther.conther import CONTHER
from sb3_conther.core.wrappers import ContextWindowWrapper
from tests.goal_envs import HiddenVelocityPointEnv
from tests.reference_layers import per_critic_layout
model = CONTHER.load({str(tmp_path / "model.zip")!r}, env=ContextWindowWrapper(HiddenVelocityPointEnv(), 3), device="cpu")
assert (model.action_l2, model.actor_q, model.target_update) == (0.25, "q1", "delayed")
assert model.replay_buffer_class is ContextHerReplayBuffer
assert model.critic.n_critics == 3 and model.policy.settings.gated
obs = dict(np.load({str(tmp_path / "obs.npz")!r}))
np.save({str(tmp_path / "actions.npy")!r}, model.predict(obs, deterministic=True)[0])
"""
    subprocess.run([sys.executable, "-c", script], check=True, cwd=ROOT)
    np.testing.assert_array_equal(np.load(tmp_path / "actions.npy"), actions)


# Target updates (Algorithm 1) and TD3 equivalence


def _pairs(model: BaseAlgorithm) -> list[tuple[th.Tensor, th.Tensor]]:
    return [
        *zip(model.critic.parameters(), model.critic_target.parameters(), strict=True),
        *zip(model.actor.parameters(), model.actor_target.parameters(), strict=True),
    ]


@pytest.mark.parametrize("policy", ["ContextTransformerPolicy", "MultiInputPolicy"])
def test_episode_target_update_moves_each_target_once(policy: str) -> None:
    context_len = 3 if policy == "ContextTransformerPolicy" else None
    kwargs: dict[str, Any] = {**FAST, "learning_starts": 10**9}  # collect only; train() is called below
    if context_len:
        kwargs["policy_kwargs"] = SMALL
    model = CONTHER(policy, make_env(context_len), replay_buffer_class=ContextHerReplayBuffer, **kwargs)
    assert (model.target_update, model.tau) == ("episode", 0.05)  # Algorithm 1 with the HER baselines' polyak
    model.learn(300)
    online_before = [online.detach().clone() for online, _ in _pairs(model)]
    targets_before = [target.detach().clone() for _, target in _pairs(model)]
    model.train(40, batch_size=32)
    tau = model.tau
    for (online, target), online_0, target_0 in zip(_pairs(model), online_before, targets_before, strict=True):
        assert not th.equal(online, online_0)  # 40 critic and 20 actor steps happened
        # theta' = tau theta + (1 - tau) theta_before: one soft update, after all 40 gradient steps.
        th.testing.assert_close(target, tau * online.detach() + (1 - tau) * target_0, rtol=1e-6, atol=1e-7)
    # TD3's schedule, from the same state, moves the targets 20 times instead.
    delayed = CONTHER(
        policy, make_env(context_len), replay_buffer_class=ContextHerReplayBuffer, target_update="delayed", **kwargs
    )
    delayed.learn(300)
    start = [target.detach().clone() for _, target in _pairs(delayed)]
    delayed.train(40, batch_size=32)
    online, target = _pairs(delayed)[0]
    assert not th.allclose(target, tau * online.detach() + (1 - tau) * start[0], rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("policy", ["ContextTransformerPolicy", "MultiInputPolicy"])
def test_td3_settings_are_td3_parameter_for_parameter(policy: str) -> None:
    """CONTHER(action_l2=0, actor_q="q1", target_update="delayed") trains exactly as SB3's TD3."""
    context_len = 3 if policy == "ContextTransformerPolicy" else None
    kwargs: dict[str, Any] = dict(
        replay_buffer_class=ContextHerReplayBuffer if context_len else HerReplayBuffer,
        policy_kwargs=SMALL if context_len else dict(net_arch=[32, 32]),
        train_freq=(1, "episode"),
        gradient_steps=10,
        tau=0.02,
        gamma=0.99,  # TD3's default, named: CONTHER's is the paper's 0.98
        action_noise=NormalActionNoise(np.zeros(2), 0.2 * np.ones(2)),
        **FAST,
    )
    # One after the other: each constructor seeds the global generators that learn() then draws from.
    ours = CONTHER(policy, make_env(context_len), action_l2=0.0, actor_q="q1", target_update="delayed", **kwargs)
    ours.learn(400)
    theirs = TD3(policy, make_env(context_len), **kwargs)
    theirs.learn(400)
    assert ours._n_updates == theirs._n_updates > 100
    assert_same_parameters(ours, theirs)


def assert_same_parameters(model: BaseAlgorithm, reference: BaseAlgorithm) -> None:
    """Both policies hold the same tensors under the same names, bit for bit."""
    mine, theirs = model.policy.state_dict(), reference.policy.state_dict()
    assert list(mine) == list(theirs)
    for name in mine:
        assert th.equal(mine[name], theirs[name]), name


def test_window_of_one_trains_exactly_as_the_plain_dict() -> None:
    """ContextWindowWrapper(context_len=0) is the unwrapped goal Dict, parameter for parameter after training."""
    kwargs: dict[str, Any] = dict(
        train_freq=(1, "episode"), gradient_steps=10, action_noise=NormalActionNoise(np.zeros(2), 0.2 * np.ones(2))
    )
    # One after the other: each constructor seeds the global generators that learn() then draws from.
    windowed = make_model(0, **kwargs)
    windowed.learn(400)
    plain = make_model(None, **kwargs)
    plain.learn(400)
    assert windowed._n_updates == plain._n_updates > 100
    assert windowed.observation_space["observation"].shape == (1, *plain.observation_space["observation"].shape)
    assert_same_parameters(windowed, plain)


def test_unknown_target_update_is_refused() -> None:
    with pytest.raises(ValueError, match="target_update must be one of"):
        make_model(3, target_update="soft")


@pytest.mark.parametrize(("task", "env_id"), [("reach", "UR3Reach-v0"), ("sinusoid", "UR3Sinusoid-v0")])
def test_a_model_whose_observation_copies_the_goal_is_refused_with_the_reason(task: str, env_id: str) -> None:
    """Models saved by sb3_conther 0.1.0 (tests/data, K=2) read a copy of the goal that the envs no longer give."""
    import gymnasium as gym

    import conther_envs  # noqa: F401

    env = ContextWindowWrapper(gym.make(env_id), context_len=2)
    with pytest.raises(ValueError, match=r"copy of the desired goal.*0\.1\.0.*train it again"):
        CONTHER.load(ROOT / "tests" / "data" / f"conther_0.1.0_{task}_k2.zip", env=env)


# Bad input


def test_loading_against_another_context_len_names_it(tmp_path: pathlib.Path) -> None:
    model = make_model(3)
    model.save(tmp_path / "model.zip")
    with pytest.raises(ValueError, match=r"context_len=3 .* context_len=2"):
        CONTHER.load(tmp_path / "model.zip", env=make_env(2))
    with pytest.raises(ValueError, match=r"context_len=3 .* context_len=0"):
        CONTHER.load(tmp_path / "model.zip", env=make_env(None))
    with pytest.raises(ValueError, match=r"ContextWindowWrapper\(env, context_len=3\)"):
        model.set_env(make_env(5))
    # the same context length loads
    assert isinstance(CONTHER.load(tmp_path / "model.zip", env=make_env(3)).critic, ContextCritic)


def test_windowed_space_with_plain_her_buffer_is_refused() -> None:
    with pytest.raises(ValueError, match=r"use sb3_conther\.ContextHerReplayBuffer"):
        make_model(3, replay_buffer_class=HerReplayBuffer)
    # without a window, SB3's HER buffer is fine
    make_model(None, replay_buffer_class=HerReplayBuffer)


def test_unknown_actor_q_is_refused() -> None:
    with pytest.raises(ValueError, match="actor_q"):
        make_model(3, actor_q="mean")


def test_non_dict_env_is_refused() -> None:
    with pytest.raises(ValueError, match="Dict"):
        CONTHER("ContextTransformerPolicy", "Pendulum-v1", **FAST)


def test_shared_features_extractor_is_refused() -> None:
    with pytest.raises(ValueError, match="share_features_extractor"):
        make_model(3, policy_kwargs={**SMALL, "share_features_extractor": True})


# Learning


def final_step_success(model: BaseAlgorithm, context_len: int, episodes: int, seed: int) -> float:
    env = make_env(context_len)
    env.reset(seed=seed)  # seeds the env's generator; evaluate_policy's resets then follow from it
    successes: list[bool] = []

    def record(locals_: dict, _: dict) -> None:
        if locals_["done"]:
            successes.append(bool(locals_["info"].get("is_success")))

    evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True, callback=record)
    return float(np.mean(successes))


@pytest.mark.slow
def test_context_learns_to_stop_where_one_step_cannot() -> None:
    """
    The point mass's velocity is hidden: stopping on the goal needs the window.

    CONTHER-v1 with K=3 against the same model reading one step (K=0); seed 0, 10k env steps each,
    success at the final step of 30 deterministic episodes (eval seed 1000).
    """
    results = {}
    threads = th.get_num_threads()
    th.set_num_threads(1)  # small nets: one thread is faster than two that wait on each other
    try:
        results = {k: train_point_mass(k) for k in (3, 0)}
    finally:
        th.set_num_threads(threads)
    print(f"final-step success rate after 10k steps: K=3 {results[3]:.2f}, K=0 {results[0]:.2f}")
    assert results[3] >= 0.6
    assert results[3] >= results[0] + 0.3


def train_point_mass(k: int) -> float:
    """CONTHER-v1 on the hidden-velocity point mass with window K+1, seed 0: final-step success rate."""
    model = CONTHER(
        "ContextTransformerPolicy",
        make_env(k),
        replay_buffer_class=ContextHerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
        learning_starts=500,
        batch_size=128,
        gamma=0.95,
        action_noise=NormalActionNoise(np.zeros(2), np.full(2, 0.2)),
        policy_kwargs=dict(net_arch=[64, 64, 64], d_model=32, ff_dim=64),
        seed=0,
        device="cpu",
    )
    model.learn(10_000)
    return final_step_success(model, k, episodes=30, seed=1000)


# Messages on loading, and the version a zip records


def test_loading_without_env_says_to_pass_one(tmp_path: pathlib.Path) -> None:
    model = make_model(3)
    model.save(tmp_path / "model.zip")
    with pytest.raises(ValueError, match=r"needs its env to compute rewards: pass env=.*custom_objects"):
        CONTHER.load(tmp_path / "model.zip")
    # As the message says: predict-only, without the buffer.
    kept = CONTHER.load(tmp_path / "model.zip", custom_objects={"replay_buffer_class": None, "replay_buffer_kwargs": {}})
    obs = window_batch(make_env(3), 4)
    np.testing.assert_array_equal(kept.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_loading_another_algorithms_zip_names_it() -> None:
    import gymnasium as gym

    import conther_envs  # noqa: F401

    env = ContextWindowWrapper(gym.make("UR3Reach-v0"), context_len=3)
    with pytest.raises(ValueError, match=r"TransformerTQCPolicy, sb3_contrib\.TQC's policy.*sb3_contrib\.TQC\.load"):
        CONTHER.load(ROOT / "tests" / "data" / "legacy" / "tqc_0.3.0_reach_k3.zip", env=env)


def test_a_zip_records_the_version_and_another_versions_zip_says_which(tmp_path: pathlib.Path) -> None:
    import zipfile

    from sb3_conther import __version__

    model = make_model(3)
    model.save(tmp_path / "model.zip")
    data = json.loads(zipfile.ZipFile(tmp_path / "model.zip").read("data"))
    assert data["sb3_conther_version"] == __version__
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # this version's zip loads without a word
        CONTHER.load(tmp_path / "model.zip", env=make_env(3))
    # The same zip as another version would have written it.
    data["sb3_conther_version"] = "0.9.1"
    with zipfile.ZipFile(tmp_path / "model.zip") as source, zipfile.ZipFile(tmp_path / "other.zip", "w") as target:
        for item in source.infolist():
            target.writestr(item, json.dumps(data) if item.filename == "data" else source.read(item.filename))
    with pytest.warns(UserWarning, match=rf"saved by sb3_conther 0\.9\.1; this is sb3_conther {re.escape(__version__)}"):
        CONTHER.load(tmp_path / "other.zip", env=make_env(3))
    with pytest.warns(UserWarning, match=r"saved by sb3_conther 0\.3\.0 or older \(no version recorded\)"):
        CONTHER.load(
            ROOT / "tests" / "data" / "legacy" / "conther_0.3.0_reach_k3.zip",
            custom_objects={"replay_buffer_class": None, "replay_buffer_kwargs": {}},
        )


def test_importing_the_package_prints_nothing() -> None:
    """gymnasium-robotics' notice about its Adroit tasks is held back; the import is silent."""
    result = subprocess.run(
        [sys.executable, "-c", "import conther_envs, sb3_conther, sb3_conther.zoo"], capture_output=True, text=True, cwd=ROOT
    )
    assert result.returncode == 0 and result.stderr == "" and result.stdout == "", result.stderr


def test_conther_with_td3s_settings_named_is_td3_with_its_defaults() -> None:
    """CONTHER's defaults are the paper's; with TD3's named, it is ``TD3()`` parameter for parameter."""
    kwargs: dict[str, Any] = dict(replay_buffer_class=HerReplayBuffer, policy_kwargs=dict(net_arch=[32, 32]), **FAST)
    td3_settings = dict(tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, exploration_noise=0.0)
    ours = CONTHER(
        "MultiInputPolicy", make_env(None), action_l2=0, actor_q="q1", target_update="delayed", **td3_settings, **kwargs
    )
    ours.learn(300)
    theirs = TD3("MultiInputPolicy", make_env(None), **kwargs)
    theirs.learn(300)
    assert ours.action_noise is None and ours._n_updates == theirs._n_updates == 250
    assert_same_parameters(ours, theirs)


def test_conthers_defaults_train_what_conther_v1_yml_trains(tmp_path: pathlib.Path) -> None:
    """CONTHER() with no settings against rl_zoo3's reading of hyperparams/conther_v1.yml: the same parameters."""
    import argparse

    from sb3_conther.zoo import ContextExperimentManager, register

    def zoo(**hyperparams: Any) -> tuple[BaseAlgorithm, Any]:
        manager = ContextExperimentManager(
            argparse.Namespace(), "conther", "UR3Reach-v0", str(tmp_path / "zoo"), n_timesteps=200, seed=0,
            config=str(ROOT / "hyperparams" / "conther_v1.yml"), device="cpu", verbose=0,
            hyperparams={"callback": None, **hyperparams},  # the epoch validation changes no parameter
        )  # fmt: skip
        setup = manager.setup_experiment()
        assert setup is not None
        # A second env as rl_zoo3 builds it (make_vec_env of the YAML's wrapper, seeded), for the defaults' model.
        return setup[0], manager.create_envs(1, no_log=True)

    register("train")
    # Every setting, at the YAML's own sizes (built only: a K=6 transformer of [256]*3 heads trains slowly here).
    zoo_model, env = zoo()
    ours = CONTHER("ContextTransformerPolicy", env, replay_buffer_class=ContextHerReplayBuffer, seed=0, device="cpu")
    settings = ("gamma", "tau", "batch_size", "learning_starts", "buffer_size", "gradient_steps", "train_freq")
    settings += ("action_l2", "actor_q", "target_update", "policy_delay", "target_policy_noise", "target_noise_clip")
    for name in settings:
        assert getattr(ours, name) == getattr(zoo_model, name), name
    assert ours.lr_schedule(1.0) == zoo_model.lr_schedule(1.0) == 1e-3
    assert type(ours.action_noise) is type(zoo_model.action_noise) and repr(ours.action_noise) == repr(zoo_model.action_noise)
    assert ours.replay_buffer.n_sampled_goal == zoo_model.replay_buffer.n_sampled_goal == 4
    assert ours.replay_buffer.goal_selection_strategy == zoo_model.replay_buffer.goal_selection_strategy
    # The policy's own settings (the window, concat_last_step, heads, transformer sizes), as it saves them.
    mine, theirs = (model.policy._get_constructor_parameters() for model in (ours, zoo_model))
    assert mine.pop("lr_schedule")(1.0) == theirs.pop("lr_schedule")(1.0)
    assert mine == theirs and mine["concat_last_step"] is True and mine["net_arch"] == [256, 256, 256]
    # Trained side by side on small networks (the same on both sides): parameter for parameter.
    small = {"policy_kwargs": "dict(d_model=16, n_heads=2, n_layers=1, ff_dim=32, net_arch=[32, 32])"}
    zoo_model, env = zoo(**small)
    zoo_model.learn(200)
    kwargs = dict(policy_kwargs=dict(d_model=16, n_heads=2, n_layers=1, ff_dim=32, net_arch=[32, 32]), seed=0, device="cpu")
    ours = CONTHER("ContextTransformerPolicy", env, replay_buffer_class=ContextHerReplayBuffer, **kwargs)
    ours.learn(200)
    assert ours._n_updates == zoo_model._n_updates == 80  # the episodes ending at steps 150 and 200, 40 each
    assert_same_parameters(ours, zoo_model)


def test_a_train_freq_in_steps_with_per_episode_targets_is_warned_about_with_its_rate() -> None:
    with pytest.warns(UserWarning, match=r"after every env step: one polyak step of tau=0.05 each time, 20x TD3's rate"):
        make_model(3, train_freq=1, gradient_steps=1)
    with pytest.warns(UserWarning, match=r"every 4 env steps: .* 5x TD3's rate"):
        make_model(3, train_freq=(4, "step"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_model(3)  # the paper's per-episode schedule
        make_model(3, train_freq=1, target_update="delayed")  # TD3's
    with pytest.raises(ValueError, match="exploration_noise is a standard deviation"):
        make_model(3, exploration_noise=-0.1)
