"""TransformerTD3Policy and its TrXL-I encoder: shapes, separate encoders, v0/v1, exact fast path, errors."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG, TD3
from torch.nn import functional as F

from sb3_conther.core.layers import ContextTransformerExtractor, GRUGate, TransformerSettings, TrXLIEncoder
from sb3_conther.core.policies import ContextCritic, TransformerTD3Policy, register_policy_aliases
from sb3_conther.core.wrappers import ContextWindowWrapper
from tests import reference_layers as ref
from tests.goal_envs import HiddenVelocityPointEnv

OBS_DIM, GOAL_DIM, ACTION_DIM = 2, 2, 2
TOKEN_DIM = OBS_DIM + GOAL_DIM
SMALL: dict[str, Any] = dict(d_model=16, n_heads=2, n_layers=2, ff_dim=24, net_arch=[32, 32, 32])


def constant_lr(_: float) -> float:
    return 1e-3


def goal_space(context_len: int | None) -> spaces.Dict:
    env = HiddenVelocityPointEnv()
    return env.observation_space if context_len is None else ContextWindowWrapper(env, context_len).observation_space


def make_policy(
    context_len: int | None = 3, policy_class: type[TransformerTD3Policy] = TransformerTD3Policy, **kwargs: Any
) -> TransformerTD3Policy:
    action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
    return policy_class(goal_space(context_len), action_space, constant_lr, **{**SMALL, **kwargs})


def batch(space: spaces.Dict, size: int = 5, seed: int = 0) -> dict[str, th.Tensor]:
    gen = th.Generator().manual_seed(seed)
    return {key: th.randn((size, *sub.shape), generator=gen) for key, sub in space.spaces.items()}


@pytest.mark.parametrize("concat_last_step", [True, False])
@pytest.mark.parametrize("context_len", [None, 0, 3])
def test_output_shapes(context_len: int | None, concat_last_step: bool) -> None:
    policy = make_policy(context_len, concat_last_step=concat_last_step)
    obs = batch(policy.observation_space)
    actions = policy.actor(obs)
    assert actions.shape == (5, ACTION_DIM)
    assert actions.abs().max() <= 1.0
    q_values = policy.critic(obs, actions)
    assert len(q_values) == 2 and all(q.shape == (5, 1) for q in q_values)
    assert policy.critic.q1_forward(obs, actions).shape == (5, 1)
    window = 1 if context_len is None else context_len + 1
    # The actor's encoder is a stack of one.
    assert policy.actor.features_extractor.encoder.pos_embedding.shape == (1, window, SMALL["d_model"])
    # predict() goes through SB3's numpy -> tensor conversion and preprocess_obs for Dict spaces
    sample = {key: value.numpy() for key, value in obs.items()}
    predicted, _ = policy.predict(sample, deterministic=True)
    assert predicted.shape == (5, ACTION_DIM)


def test_window_of_one_equals_unwindowed_space() -> None:
    """A space with no window reads the same as a window of one step (context_len=0)."""
    th.manual_seed(0)
    flat = make_policy(None)
    th.manual_seed(0)
    windowed = make_policy(0)
    obs = batch(flat.observation_space)
    obs_windowed = {key: value.unsqueeze(1) if key != "achieved_goal" else value for key, value in obs.items()}
    assert th.equal(flat.actor(obs), windowed.actor(obs_windowed))


def parameter_ids(module: th.nn.Module) -> set[int]:
    return {p.data_ptr() for p in module.parameters()}


critic_rows = ref.critic_rows


def storage_spans(tensors: list[th.Tensor]) -> list[tuple[int, int]]:
    return [(t.data_ptr(), t.data_ptr() + t.numel() * t.element_size()) for t in tensors]


@pytest.mark.parametrize("policy_class", [TransformerTD3Policy, ref.PerCriticTD3Policy], ids=["stacked", "reference"])
def test_every_network_has_its_own_encoder(policy_class: type[TransformerTD3Policy]) -> None:
    policy = make_policy(n_critics=3, policy_class=policy_class)
    for critic in (policy.critic, policy.critic_target):
        assert isinstance(critic, ContextCritic if policy_class is TransformerTD3Policy else ref.PerCriticContextCritic)
        assert critic.features_extractor is None  # BaseModel's attribute, unused: no encoder is shared
        rows = critic_rows(critic)
        assert len(rows) == 3 and all(rows)
        # every parameter of the layout belongs to exactly one Q-value
        assert sum(p.numel() for row in rows for p in row.values()) == sum(p.numel() for p in critic.parameters())
        for i in range(3):
            assert any(name.startswith(f"features_extractors.{i}.encoder.") for name in rows[i])
            for j in range(i + 1, 3):
                # distinct memory: no byte of Q_i's parameters is one of Q_j's
                for start_i, end_i in storage_spans(list(rows[i].values())):
                    for start_j, end_j in storage_spans(list(rows[j].values())):
                        assert end_i <= start_j or end_j <= start_i
                # independently initialised, not copies
                proj = "features_extractors.{}.encoder.token_proj.weight"
                assert not th.equal(rows[i][proj.format(i)], rows[j][proj.format(j)])
    # online and target copies: distinct storage, equal values after _build
    assert not parameter_ids(policy.critic) & parameter_ids(policy.critic_target)
    assert not parameter_ids(policy.actor) & parameter_ids(policy.actor_target)
    assert not parameter_ids(policy.actor) & parameter_ids(policy.critic)
    for online, target in ((policy.critic, policy.critic_target), (policy.actor, policy.actor_target)):
        for (name, p), (target_name, p_target) in zip(online.state_dict().items(), target.state_dict().items(), strict=True):
            assert name == target_name and th.equal(p, p_target)
    assert not policy.critic_target.training and not policy.actor_target.training
    # every encoder's parameters are in the optimizer that trains it
    critic_params = {id(p) for group in policy.critic.optimizer.param_groups for p in group["params"]}
    assert all(id(p) in critic_params for p in policy.critic.parameters())


def test_v0_v1_differ_only_by_last_step_concatenation() -> None:
    th.manual_seed(0)
    v1 = make_policy(concat_last_step=True)
    th.manual_seed(0)
    v0 = make_policy(concat_last_step=False)
    d_model = SMALL["d_model"]
    assert v1.actor.mu[0].in_features == d_model + TOKEN_DIM
    assert v0.actor.mu[0].in_features == d_model
    assert v1.critic.q_heads[0].in_features == d_model + TOKEN_DIM + ACTION_DIM
    assert v0.critic.q_heads[0].in_features == d_model + ACTION_DIM
    # Same seed, same encoder: v1's features are v0's followed by the raw last-step token.
    obs = batch(v1.observation_space)
    features_v1 = v1.actor.extract_features(obs, v1.actor.features_extractor)
    features_v0 = v0.actor.extract_features(obs, v0.actor.features_extractor)
    last_step = th.cat([obs["observation"][:, -1], obs["desired_goal"][:, -1]], dim=1)
    assert th.equal(features_v1, th.cat([features_v0, last_step], dim=1))
    # ... and the head's extra input columns are the only other difference in parameter count
    extra = (v1.actor.mu[0].in_features - v0.actor.mu[0].in_features) * v1.actor.mu[0].out_features
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(v1.actor) - count(v0.actor) == extra
    assert count(v1.critic) - count(v0.critic) == 2 * extra


def test_achieved_goal_is_not_read() -> None:
    policy = make_policy()
    obs = batch(policy.observation_space)
    other = dict(obs, achieved_goal=obs["achieved_goal"] + 10.0)
    assert th.equal(policy.actor(obs), policy.actor(other))


# A straightforward TrXL-I over all tokens, written from the paper's equations, on the per-module
# reference (tests.reference_layers), for comparison.


def reference_gate(gate: ref.GRUGate, x: th.Tensor, y: th.Tensor) -> th.Tensor:
    d = x.shape[-1]
    w_r, w_z, w_g = gate.w_y.weight[:d], gate.w_y.weight[d : 2 * d], gate.w_y.weight[2 * d :]
    u_r, u_z, u_g = gate.u_rz.weight[:d], gate.u_rz.weight[d:], gate.u_g.weight
    r = th.sigmoid(y @ w_r.T + x @ u_r.T)
    z = th.sigmoid(y @ w_z.T + x @ u_z.T - gate.gate_bias)
    h = th.tanh(y @ w_g.T + (r * x) @ u_g.T)
    return (1 - z) * x + z * h


def reference_block(block: ref.TrXLIBlock, x: th.Tensor) -> th.Tensor:
    d, n_heads = block.d_model, block.n_heads
    hd = d // n_heads
    h = F.layer_norm(x, (d,), block.norm_attn.weight, block.norm_attn.bias)
    qkv = h @ block.qkv.weight.T + block.qkv.bias
    q, k, v = qkv[..., :d], qkv[..., d : 2 * d], qkv[..., 2 * d :]
    heads = []
    for i in range(n_heads):
        part = slice(i * hd, (i + 1) * hd)
        weights = th.softmax(q[..., part] @ k[..., part].transpose(1, 2) / hd**0.5, dim=-1)
        heads.append(weights @ v[..., part])
    y = th.relu(th.cat(heads, dim=-1) @ block.out.weight.T + block.out.bias)
    x = x + y if block.gate_attn is None else reference_gate(block.gate_attn, x, y)
    h = F.layer_norm(x, (d,), block.norm_ff.weight, block.norm_ff.bias)
    ff1, ff2 = block.ff[0], block.ff[2]
    y = th.relu(th.relu(h @ ff1.weight.T + ff1.bias) @ ff2.weight.T + ff2.bias)
    return x + y if block.gate_ff is None else reference_gate(block.gate_ff, x, y)


def reference_encoder(encoder: ref.TrXLIEncoder, tokens: th.Tensor) -> th.Tensor:
    x = tokens @ encoder.token_proj.weight.T + encoder.token_proj.bias + encoder.pos_embedding
    for block in encoder.blocks:
        x = reference_block(block, x)
    return x[:, -1]


def stacked(encoders: list[ref.TrXLIEncoder]) -> TrXLIEncoder:
    """The package's encoder holding ``encoders`` as its copies (row j: encoder j's parameters)."""
    first = encoders[0]
    stack = TrXLIEncoder(first.token_proj.in_features, first.window_len, first.settings, n_stack=len(encoders))
    states = [encoder.state_dict() for encoder in encoders]
    stack.load_state_dict({name: th.stack([state[name] for state in states]) for name in states[0]})
    return stack.to(first.pos_embedding.dtype)


@pytest.mark.parametrize("gated", [False, True])
@pytest.mark.parametrize(("n_heads", "n_layers", "window"), [(1, 1, 7), (2, 2, 7), (4, 3, 5), (2, 2, 1)])
def test_last_token_fast_path_equals_full_reference(gated: bool, n_heads: int, n_layers: int, window: int) -> None:
    th.manual_seed(0)
    settings = TransformerSettings(d_model=16, n_heads=n_heads, n_layers=n_layers, ff_dim=24, gated=gated)
    references = [ref.TrXLIEncoder(TOKEN_DIM, window, settings).double() for _ in range(2)]
    if gated:  # bias 0 so that the gates mix strongly and any mistake shows
        for block in (block for encoder in references for block in encoder.blocks):
            for gate in (block.gate_attn, block.gate_ff):
                assert gate is not None
                gate.gate_bias.data.zero_()
    tokens = th.randn(6, window, TOKEN_DIM, dtype=th.float64)
    expected = [reference_encoder(encoder, tokens) for encoder in references]
    # The per-module reference, a stack of one, and a stack of two: each copy is the paper's encoder.
    for encoder, want in zip(references, expected, strict=True):
        th.testing.assert_close(encoder(tokens), want, rtol=1e-10, atol=1e-10)
        th.testing.assert_close(stacked([encoder])(tokens)[0], want, rtol=1e-10, atol=1e-10)
    package = stacked(references)
    th.testing.assert_close(package(tokens), th.stack(expected), rtol=1e-10, atol=1e-10)
    # and block by block: the last-only mode is the full block read at its last token
    x = th.randn(2, 6, window, 16, dtype=th.float64)
    for index, block in enumerate(package.blocks):
        th.testing.assert_close(block(x, last_only=True), block(x)[:, :, -1:], rtol=1e-10, atol=1e-10)
        want = th.stack([reference_block(encoder.blocks[index], x[j]) for j, encoder in enumerate(references)])
        th.testing.assert_close(block(x), want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "variant",
    [dict(), dict(gated=True, gate_bias=0.5), dict(n_layers=3, n_heads=4), dict(concat_last_step=False)],
    ids=str,
)
@pytest.mark.parametrize("context_len", [3, None])
def test_a_stack_of_one_is_the_per_module_encoder_bit_for_bit(variant: dict[str, Any], context_len: int | None) -> None:
    """The actor's encoder: 0.3.0's per-module numbers exactly, from the same draws, forward and backward (float32)."""
    space = goal_space(context_len)
    settings = TransformerSettings(**{**dict(d_model=16, n_heads=2, ff_dim=24), **variant})
    th.manual_seed(0)
    reference = ref.ReferenceExtractor(space, settings)
    th.manual_seed(0)
    package = ContextTransformerExtractor(space, settings)
    for (name, p_ref), (_, p_pkg) in zip(reference.named_parameters(), package.named_parameters(), strict=True):
        assert p_pkg.shape == (1, *p_ref.shape) and th.equal(p_pkg[0], p_ref), name
    obs = batch(space, size=32)
    outputs = [extractor(obs) for extractor in (reference, package)]
    assert th.equal(outputs[0], outputs[1])
    weights = th.randn_like(outputs[0])
    for output in outputs:
        (output * weights).sum().backward()
    for (name, p_ref), (_, p_pkg) in zip(reference.named_parameters(), package.named_parameters(), strict=True):
        assert p_ref.grad is not None and p_pkg.grad is not None
        assert th.equal(p_pkg.grad[0], p_ref.grad), name


def test_gru_gate_starts_near_identity() -> None:
    th.manual_seed(0)
    gate = GRUGate(16, gate_bias=2.0)
    x, y = th.randn(1, 8, 16), th.randn(1, 8, 16)  # a stack of one
    # z = sigmoid(. - 2) is about 0.12: the output stays closer to x than to the candidate
    assert (gate(x, y) - x).abs().mean() < 0.5 * (x.abs().mean())


def test_constructor_parameters_rebuild_the_policy() -> None:
    policy = make_policy(concat_last_step=False, gated=True, gate_bias=1.5, n_critics=3)
    params = policy._get_constructor_parameters()
    for key, value in dict(
        d_model=16, n_heads=2, n_layers=2, ff_dim=24, gated=True, gate_bias=1.5, concat_last_step=False
    ).items():
        assert params[key] == value
    assert "features_extractor_class" not in params
    rebuilt = TransformerTD3Policy(**params)
    rebuilt.load_state_dict(policy.state_dict())
    obs = batch(policy.observation_space)
    assert th.equal(rebuilt.actor(obs), policy.actor(obs))


def test_registered_aliases() -> None:
    register_policy_aliases()
    assert TD3.policy_aliases["ContextTransformerPolicy"] is TransformerTD3Policy
    assert DDPG.policy_aliases["ContextTransformerPolicy"] is TransformerTD3Policy


def test_importing_the_package_registers_the_alias() -> None:
    code = (
        "import sb3_conther\n"
        "from stable_baselines3 import DDPG, TD3\n"
        "assert TD3.policy_aliases['ContextTransformerPolicy'] is sb3_conther.TransformerTD3Policy\n"
        "assert DDPG.policy_aliases['ContextTransformerPolicy'] is sb3_conther.TransformerTD3Policy\n"
        "assert sb3_conther.CONTHER.policy_aliases['ContextTransformerPolicy'] is sb3_conther.TransformerTD3Policy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# Bad input


def test_non_dict_space_is_refused() -> None:
    box = spaces.Box(-1.0, 1.0, (4,), np.float32)
    with pytest.raises(ValueError, match="Dict"):
        TransformerTD3Policy(box, spaces.Box(-1.0, 1.0, (2,), np.float32), constant_lr)


def test_shared_features_extractor_is_refused() -> None:
    with pytest.raises(ValueError, match="share_features_extractor"):
        make_policy(share_features_extractor=True)


def test_window_lengths_must_agree() -> None:
    space = goal_space(4)
    space.spaces["desired_goal"] = spaces.Box(-1.0, 1.0, (3, GOAL_DIM), np.float32)
    with pytest.raises(ValueError, match="context_len"):
        TransformerTD3Policy(space, spaces.Box(-1.0, 1.0, (2,), np.float32), constant_lr)
    with pytest.raises(ValueError, match="ContextWindowWrapper"):
        ContextTransformerExtractor(space)


def test_windowed_observation_with_unwindowed_goal_is_refused() -> None:
    space = goal_space(4)
    space.spaces["desired_goal"] = spaces.Box(-1.0, 1.0, (GOAL_DIM,), np.float32)
    with pytest.raises(ValueError, match=r"\(K\+1, dim\)"):
        ContextTransformerExtractor(space)


def test_heads_must_divide_d_model() -> None:
    with pytest.raises(ValueError, match="multiple of n_heads"):
        make_policy(d_model=16, n_heads=3)


def test_fused_adam_is_plain_adam_to_float_rounding() -> None:
    """The default fused Adam takes the per-tensor loop's steps, given the same gradients."""
    plain = make_policy(optimizer_kwargs={"foreach": False})
    fused = make_policy()
    assert fused.critic.optimizer.defaults["fused"] and not plain.critic.optimizer.defaults["fused"]
    fused.load_state_dict(plain.state_dict())
    obs = batch(plain.observation_space, size=32)
    actions = th.rand(32, ACTION_DIM) * 2 - 1
    start = {name: value.clone() for name, value in plain.state_dict().items()}
    for _ in range(5):
        loss = sum(q.pow(2).mean() for q in plain.critic(obs, actions)) - plain.actor(obs).sum()
        for policy in (plain, fused):
            policy.critic.optimizer.zero_grad()
            policy.actor.optimizer.zero_grad()
        loss.backward()  # type: ignore[union-attr]
        # The same gradients for both: Adam turns rounding noise in a near-zero gradient into a full step,
        # so gradients computed twice would test that noise, not the optimizer.
        for p_plain, p_fused in zip(plain.parameters(), fused.parameters(), strict=True):
            p_fused.grad = None if p_plain.grad is None else p_plain.grad.clone()
        for policy in (plain, fused):
            policy.critic.optimizer.step()
            policy.actor.optimizer.step()
    for (name, a), b in zip(plain.state_dict().items(), fused.state_dict().values(), strict=True):
        th.testing.assert_close(a, b, rtol=1e-6, atol=1e-7, msg=name)
    assert not th.equal(plain.state_dict()["actor.mu.0.weight"], start["actor.mu.0.weight"])
