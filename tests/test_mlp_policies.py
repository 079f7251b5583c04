"""ContextMlpPolicy: SB3's MultiInputPolicy on plain and windowed goal Dicts, its LayerNorm option, frame stacking."""

from __future__ import annotations

import pathlib
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
import torch as th
from sb3_contrib import TQC
from stable_baselines3 import SAC, TD3, HerReplayBuffer
from stable_baselines3.common.base_class import BaseAlgorithm
from torch import nn

from sb3_conther import CONTHER, ContextHerReplayBuffer, ContextWindowWrapper, MlpSACPolicy, MlpTD3Policy, MlpTQCPolicy
from sb3_conther.core.buffers import check_replay_buffer
from sb3_conther.core.mlp_policies import with_layer_norm
from tests.counting_env import CountingGoalEnv
from tests.goal_envs import HiddenVelocityPointEnv

ROOT = pathlib.Path(__file__).resolve().parents[1]
ALGOS: dict[str, type[BaseAlgorithm]] = {"td3": TD3, "conther": CONTHER, "sac": SAC, "tqc": TQC}
POLICIES = {"td3": MlpTD3Policy, "conther": MlpTD3Policy, "sac": MlpSACPolicy, "tqc": MlpTQCPolicy}
FAST: dict[str, Any] = dict(learning_starts=50, batch_size=32, buffer_size=2_000, seed=0, device="cpu")
NET = [32, 24]


def make_env(context_len: int | None) -> Any:
    env = HiddenVelocityPointEnv()
    return env if context_len is None else ContextWindowWrapper(env, context_len)


def make_model(algo: str, context_len: int | None, layer_norm: bool = True, **kwargs: Any) -> Any:
    kwargs = {"policy_kwargs": dict(net_arch=NET, layer_norm=layer_norm), **FAST, **kwargs}
    return ALGOS[algo]("ContextMlpPolicy", make_env(context_len), replay_buffer_class=ContextHerReplayBuffer, **kwargs)


def layer_norm_widths(module: nn.Module) -> list[int]:
    return [int(m.normalized_shape[0]) for m in module.modules() if isinstance(m, nn.LayerNorm)]


def hidden_linear_followed_by_norm(sequential: nn.Sequential, n_hidden: int) -> None:
    layers = list(sequential)
    linear = [i for i, layer in enumerate(layers) if isinstance(layer, nn.Linear)]
    for i in linear[:n_hidden]:
        assert isinstance(layers[i + 1], nn.LayerNorm) and isinstance(layers[i + 2], nn.ReLU), sequential
    for i in linear[n_hidden:]:  # the output layer has no norm after it
        assert i + 1 == len(layers) or not isinstance(layers[i + 1], nn.LayerNorm), sequential


@pytest.mark.parametrize("context_len", [None, 3])
@pytest.mark.parametrize("algo", list(ALGOS))
def test_layer_norm_is_in_the_actor_and_in_every_critic(algo: str, context_len: int | None) -> None:
    model = make_model(algo, context_len, policy_kwargs=dict(net_arch=NET, layer_norm=True, n_critics=3))
    policy = model.policy
    assert type(policy) is POLICIES[algo] and policy.layer_norm
    actor_trunk = policy.actor.mu if algo in ("td3", "conther") else policy.actor.latent_pi
    hidden_linear_followed_by_norm(actor_trunk, len(NET))
    assert layer_norm_widths(policy.actor) == NET
    assert len(policy.critic.q_networks) == 3
    for j, q_net in enumerate(policy.critic.q_networks):
        assert getattr(policy.critic, f"qf{j}") is q_net  # registered, so optimised, saved and polyak-updated
        hidden_linear_followed_by_norm(q_net, len(NET))
    assert layer_norm_widths(policy.critic) == NET * 3
    critic_params = {id(p) for p in policy.critic.parameters()}
    optimised = {id(p) for group in policy.critic.optimizer.param_groups for p in group["params"]}
    norms = [p for m in policy.critic.modules() if isinstance(m, nn.LayerNorm) for p in m.parameters()]
    assert norms and {id(p) for p in norms} <= optimised == critic_params
    target_norms = [m for m in policy.critic_target.modules() if isinstance(m, nn.LayerNorm)]
    assert len(target_norms) == 3 * len(NET)
    model.learn(120)  # trains: the norms' parameters move
    moved = [not th.equal(m.weight, th.ones_like(m.weight)) for m in policy.critic.modules() if isinstance(m, nn.LayerNorm)]
    assert all(moved)


@pytest.mark.parametrize("algo", ["td3", "sac", "tqc"])
def test_without_layer_norm_it_is_sb3s_multi_input_policy_parameter_for_parameter(algo: str) -> None:
    kwargs = dict(replay_buffer_class=HerReplayBuffer, policy_kwargs=dict(net_arch=NET), **FAST)
    ours = ALGOS[algo]("ContextMlpPolicy", make_env(None), **kwargs)
    ours.learn(200)
    theirs = ALGOS[algo]("MultiInputPolicy", make_env(None), **kwargs)
    theirs.learn(200)
    mine, reference = ours.policy.state_dict(), theirs.policy.state_dict()
    assert list(mine) == list(reference)
    for name in mine:
        assert th.equal(mine[name], reference[name]), name


def test_layer_norm_keeps_the_upstream_layers_and_their_initial_weights() -> None:
    """The norms go between the layers the upstream policy built: the same linear weights from the same seed."""
    plain, normed = make_model("td3", None, layer_norm=False), make_model("td3", None, layer_norm=True)

    def linear_weights(model: Any) -> list[th.Tensor]:
        parts = [model.policy.actor.mu, *model.policy.critic.q_networks, model.policy.actor_target.mu]
        return [p for part in parts for m in part if isinstance(m, nn.Linear) for p in (m.weight, m.bias)]

    assert len(linear_weights(plain)) == 4 * (len(NET) + 1) * 2
    for a, b in zip(linear_weights(plain), linear_weights(normed), strict=True):
        assert th.equal(a, b)
    # Nothing else is new: the norms' weight and bias, for the actor, the critics and their targets.
    n_norms = sum(isinstance(m, nn.LayerNorm) for m in normed.policy.modules())
    assert n_norms == 6 * len(NET)
    assert len(normed.policy.state_dict()) == len(plain.policy.state_dict()) + 2 * n_norms


def test_with_layer_norm_matches_create_mlps_post_linear_modules() -> None:
    from stable_baselines3.common.torch_layers import create_mlp

    built = nn.Sequential(*create_mlp(5, 2, [8, 6], nn.ReLU, squash_output=True, post_linear_modules=[nn.LayerNorm]))
    ours = with_layer_norm(nn.Sequential(*create_mlp(5, 2, [8, 6], nn.ReLU, squash_output=True)))
    assert [type(m) for m in ours] == [type(m) for m in built]
    trunk = with_layer_norm(nn.Sequential(*create_mlp(5, -1, [8, 6], nn.ReLU)), output_layer=False)
    assert [type(m) for m in trunk] == [nn.Linear, nn.LayerNorm, nn.ReLU] * 2


@pytest.mark.parametrize(("algo", "context_len"), [("conther", 3), ("td3", None), ("tqc", 3), ("sac", None)])
def test_save_and_load_give_the_same_actions_in_a_fresh_process(algo: str, context_len: int | None, tmp_path: Any) -> None:
    model = make_model(algo, context_len)
    model.learn(150)
    model.save(tmp_path / "model.zip")
    env = make_env(context_len)
    obs, _ = env.reset(seed=3)
    rows = [obs]
    for _ in range(9):
        obs, *_ = env.step(env.action_space.sample())
        rows.append(obs)
    batch = {key: np.stack([row[key] for row in rows]) for key in rows[0]}
    np.savez(tmp_path / "obs.npz", **batch)
    actions, _ = model.predict(batch, deterministic=True)
    script = f"""
import numpy as np
import torch as th
from sb3_contrib import TQC
from stable_baselines3 import SAC, TD3
from sb3_conther import CONTHER
from sb3_conther.core.wrappers import ContextWindowWrapper
from tests.goal_envs import HiddenVelocityPointEnv
th.set_num_threads({th.get_num_threads()})  # as in this process: the same reductions, the same rounding
env = HiddenVelocityPointEnv() if {context_len!r} is None else ContextWindowWrapper(HiddenVelocityPointEnv(), {context_len!r})
model = {ALGOS[algo].__name__}.load({str(tmp_path / "model.zip")!r}, env=env, device="cpu")
assert type(model.policy).__name__ == {POLICIES[algo].__name__!r} and model.policy.layer_norm
assert sum(isinstance(m, th.nn.LayerNorm) for m in model.policy.actor.modules()) == {len(NET)}
obs = dict(np.load({str(tmp_path / "obs.npz")!r}))
np.save({str(tmp_path / "actions.npy")!r}, model.predict(obs, deterministic=True)[0])
"""
    subprocess.run([sys.executable, "-c", script], check=True, cwd=ROOT)
    np.testing.assert_array_equal(np.load(tmp_path / "actions.npy"), actions)


def test_frame_stacking_reads_the_flattened_window() -> None:
    model = CONTHER(
        "ContextMlpPolicy", ContextWindowWrapper(CountingGoalEnv(), 3), replay_buffer_class=ContextHerReplayBuffer, **FAST
    )
    env = model.get_env()
    obs = env.reset()
    for _ in range(4):
        obs, *_ = env.step(np.zeros((1, 2), np.float32))
    tensors, _ = model.policy.obs_to_tensor(obs)
    features = model.policy.actor.extract_features(tensors, model.policy.actor.features_extractor)
    # CombinedExtractor: the keys in sorted order, each flattened step after step.
    expected = np.concatenate([obs["achieved_goal"][0], obs["desired_goal"][0].ravel(), obs["observation"][0].ravel()])
    np.testing.assert_array_equal(features[0].numpy(), expected)
    assert obs["desired_goal"].shape == (1, 4, 3) and obs["observation"].shape == (1, 4, 4)


def test_frame_stacking_relabels_whole_windows() -> None:
    """Every goal of a relabelled window, at t and at t+1, is its one new goal; real windows keep the moving goals."""
    context_len = 3
    model = CONTHER(
        "ContextMlpPolicy",
        ContextWindowWrapper(CountingGoalEnv(), context_len),
        replay_buffer_class=ContextHerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
        **{**FAST, "learning_starts": 10_000},  # fill the buffer only
    )
    model.learn(300)
    buffer = model.replay_buffer
    np.random.seed(0)
    batch_size = 200
    data = buffer.sample(batch_size)
    n_virtual = int(buffer.her_ratio * batch_size)
    assert n_virtual == 160
    obs = {key: value.numpy() for key, value in data.observations.items()}
    next_obs = {key: value.numpy() for key, value in data.next_observations.items()}
    rewards = data.rewards.numpy().ravel()
    # The observation's last step is [column, episode, t, last action]: the transition's identity.
    c, e, t = obs["observation"][:, -1, 0], obs["observation"][:, -1, 1], obs["observation"][:, -1, 2]
    steps_back = np.arange(context_len, -1, -1)
    for row in range(batch_size):
        window, next_window = obs["desired_goal"][row], next_obs["desired_goal"][row]
        if row < batch_size - n_virtual:  # real: each step's own goal, [c, e, -100 - t_i], clamped at the episode start
            t_i = np.maximum(t[row] - steps_back, 0)
            np.testing.assert_array_equal(window, np.stack([np.full(4, c[row]), np.full(4, e[row]), -100 - t_i], axis=1))
            np.testing.assert_array_equal(next_window[-1], [c[row], e[row], -100 - (t[row] + 1)])
            continue
        goal = window[-1]
        np.testing.assert_array_equal(window, np.tile(goal, (context_len + 1, 1)))
        np.testing.assert_array_equal(next_window, np.tile(goal, (context_len + 1, 1)))
        # "future": an achieved goal of the same episode, after this step
        assert goal[0] == c[row] and goal[1] == e[row] and goal[2] >= t[row] + 1
        expected = 0.0 if goal[2] == t[row] + 1 else -1.0  # recomputed: next achieved [c, e, t + 1] against it
        assert rewards[row] == expected
    # the moving goals make the check bite: real windows do hold different goals per step
    real = obs["desired_goal"][: batch_size - n_virtual]
    assert np.any(real[:, 0] != real[:, -1])


def test_bad_layer_norm_and_buffer_are_refused_with_what_to_change() -> None:
    with pytest.raises(TypeError, match="layer_norm is True or False"):
        make_model("td3", None, policy_kwargs=dict(layer_norm="yes"))
    td3 = TD3("ContextMlpPolicy", make_env(3), replay_buffer_class=HerReplayBuffer, **FAST)
    with pytest.raises(ValueError, match=r"use sb3_conther\.ContextHerReplayBuffer"):
        check_replay_buffer(td3)  # SB3's TD3: when training starts (EpochEvalCallback and the zoo call it)
    with pytest.raises(ValueError, match=r"use sb3_conther\.ContextHerReplayBuffer"):
        CONTHER("ContextMlpPolicy", make_env(3), replay_buffer_class=HerReplayBuffer, **FAST)
