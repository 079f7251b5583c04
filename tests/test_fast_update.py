"""The fast update (stacked critics, last-token attention, frozen heads) against the per-module reference."""

from __future__ import annotations

import math
import pathlib
import pickle
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.logger import configure
from torch import nn

from sb3_conther.conther import CONTHER
from sb3_conther.core.layers import StackedLinear, TransformerSettings, TrXLIEncoder
from sb3_conther.core.policies import ContextCritic, TransformerTD3Policy
from sb3_conther.core.wrappers import ContextWindowWrapper
from tests import reference_layers as ref
from tests.goal_envs import HiddenVelocityPointEnv

SMALL: dict[str, Any] = dict(d_model=16, n_heads=2, n_layers=1, ff_dim=24, net_arch=[32, 32, 32])
# Every architecture switch the batched critic must follow.
VARIANTS: list[dict[str, Any]] = [
    dict(),
    dict(concat_last_step=False),
    dict(gated=True),
    dict(n_layers=2),
    dict(n_critics=3),
    dict(n_critics=1),
]


def make_env(context_len: int | None) -> HiddenVelocityPointEnv | ContextWindowWrapper:
    env = HiddenVelocityPointEnv()
    return env if context_len is None else ContextWindowWrapper(env, context_len)


def make_model(batched: bool, context_len: int | None = 3, **kwargs: Any) -> CONTHER:
    """
    A CONTHER model on the point mass, its buffer filled with the same random transitions for every call:
    the package's (``batched``) or the per-module reference (``tests.reference_layers``).
    """
    algo_kwargs = {key: kwargs.pop(key) for key in ("actor_q", "policy_delay") if key in kwargs}
    model = CONTHER(
        "ContextTransformerPolicy" if batched else ref.PerCriticTD3Policy,
        make_env(context_len),
        replay_buffer_class=DictReplayBuffer,
        buffer_size=200,
        policy_kwargs={**SMALL, **kwargs},
        seed=0,
        device="cpu",
        **algo_kwargs,
    )
    buffer = model.replay_buffer
    assert isinstance(buffer, DictReplayBuffer)
    rng = np.random.default_rng(1)
    for store in (buffer.observations, buffer.next_observations):
        for key, array in store.items():
            store[key] = rng.standard_normal(array.shape).astype(array.dtype)
    buffer.actions = rng.uniform(-1, 1, buffer.actions.shape).astype(np.float32)
    buffer.rewards = -(rng.random(buffer.rewards.shape) < 0.9).astype(np.float32)
    buffer.dones = (rng.random(buffer.dones.shape) < 0.05).astype(np.float32)
    buffer.full = True
    model.set_logger(configure(None, []))
    return model


def per_critic(state: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    """``state`` in the reference's layout (a copy): critics per Q-value, the actor's encoder without its stack axis."""
    return ref.per_critic_layout(state)


def grads_of(model: CONTHER, prefix: str) -> dict[str, th.Tensor]:
    """Gradients of the policy's parameters under ``prefix``, in the reference's layout; zeros where there is none."""
    grads = {name: th.zeros_like(p) if p.grad is None else p.grad.clone() for name, p in model.policy.named_parameters()}
    if not isinstance(model.policy, ref.PerCriticMixin):
        grads = per_critic(grads)
    return {name: grad for name, grad in grads.items() if name.startswith(prefix)}


def losses(model: CONTHER, batch_size: int = 64) -> dict[str, Any]:
    """
    The critic loss and the actor loss of one fixed batch as CONTHER.train computes them, each with the
    gradients its backward gives (the critic's, then the actor's).
    """
    data = sample(model, batch_size)
    th.manual_seed(7)  # the target policy noise
    critic_loss = model.critic_loss(data)
    model.policy.zero_grad()
    critic_loss.backward()
    critic_grads = grads_of(model, "critic.")
    actor_loss, _, _ = model.actor_loss(data.observations)
    model.actor.optimizer.zero_grad()
    actor_loss.backward()
    return dict(
        critic_loss=critic_loss.detach(),
        critic_grads=critic_grads,
        actor_loss=actor_loss.detach(),
        actor_grads=grads_of(model, "actor."),
    )


def sample(model: CONTHER, batch_size: int = 64) -> Any:
    np.random.seed(3)
    return model.replay_buffer.sample(batch_size)  # type: ignore[union-attr]


def assert_states_close(a: dict[str, th.Tensor], b: dict[str, th.Tensor], **tolerance: float) -> None:
    assert set(a) == set(b), set(a) ^ set(b)
    for name in a:
        th.testing.assert_close(a[name], b[name], msg=name, **tolerance)


@pytest.mark.parametrize("context_len", [3, None])
@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: ",".join(f"{k}={w}" for k, w in v.items()) or "default")
def test_batched_critic_is_the_per_critic_model_stacked(variant: dict[str, Any], context_len: int | None) -> None:
    """Same seed, same model: the stacked parameters are the per-critic ones, drawn in the same order."""
    th.manual_seed(0)
    plain = make_model(False, context_len, **variant)
    rng_after_plain = th.get_rng_state()
    th.manual_seed(0)
    batched = make_model(True, context_len, **variant)
    assert th.equal(rng_after_plain, th.get_rng_state())  # the rest of a run draws the same numbers
    assert isinstance(plain.critic, ref.PerCriticContextCritic)
    assert isinstance(batched.critic, ContextCritic)
    mine, reference = per_critic(batched.policy.state_dict()), plain.policy.state_dict()
    assert set(mine) == set(reference)
    for name in reference:
        assert th.equal(mine[name], reference[name]), name
    # and the same Q-values, from every entry point
    data = sample(plain)
    for method in ("forward", "all_q_forward"):
        expected = getattr(plain.critic, method)(data.observations, data.actions)
        actual = getattr(batched.critic, method)(data.observations, data.actions)
        assert len(actual) == len(expected) == batched.critic.n_critics
        for q_batched, q_plain in zip(actual, expected, strict=True):
            assert q_batched.shape == (64, 1)
            th.testing.assert_close(q_batched, q_plain)
    th.testing.assert_close(
        batched.critic.q1_forward(data.observations, data.actions), plain.critic.q1_forward(data.observations, data.actions)
    )
    # The actor's encoder, a stack of one, computes the reference's numbers bit for bit.
    assert th.equal(batched.actor(data.observations), plain.actor(data.observations))


@pytest.mark.parametrize("actor_q", ["min", "q1"])
@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: ",".join(f"{k}={w}" for k, w in v.items()) or "default")
def test_fast_update_has_the_losses_and_gradients_of_the_plain_one(variant: dict[str, Any], actor_q: str) -> None:
    """Critic and actor losses and every gradient (encoders, heads, actor) agree on a fixed batch."""
    plain, batched = (make_model(flag, actor_q=actor_q, **variant) for flag in (False, True))
    batched.policy.load_state_dict(plain.policy.state_dict())  # per-critic state into the stacked layout
    mine, reference = losses(batched), losses(plain)
    th.testing.assert_close(mine["critic_loss"], reference["critic_loss"])
    th.testing.assert_close(mine["actor_loss"], reference["actor_loss"])
    for grads in ("critic_grads", "actor_grads"):
        assert set(mine[grads]) == set(reference[grads]) and mine[grads]
        for name, expected in reference[grads].items():
            # Near-zero gradients (the attention key biases': mathematically zero) carry float noise only.
            th.testing.assert_close(mine[grads][name], expected, rtol=1e-4, atol=1e-6, msg=name)


def test_fast_update_takes_the_plain_optimizer_steps() -> None:
    """Given the same gradients, the stacked parameters move as the per-critic ones (fused Adam, several steps)."""
    plain, batched = make_model(False), make_model(True)
    batched.policy.load_state_dict(plain.policy.state_dict())
    params = {name: p for name, p in batched.policy.named_parameters()}
    for _ in range(3):
        losses(plain)
        # The plain gradients, stacked as the parameters are, so that Adam sees the very same numbers.
        grads = {name: th.zeros_like(p) if p.grad is None else p.grad for name, p in plain.policy.named_parameters()}
        grads = ref.to_package_layout(grads)
        for name, p in params.items():
            p.grad = grads[name].clone()
        for model in (plain, batched):
            model.critic.optimizer.step()
            model.actor.optimizer.step()
    assert_states_close(per_critic(batched.policy.state_dict()), plain.policy.state_dict(), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize(
    "variant", [dict(), dict(concat_last_step=False, gated=True), dict(n_critics=1), dict(context_len=None)], ids=str
)
def test_fast_train_follows_the_plain_train(variant: dict[str, Any]) -> None:
    """CONTHER.train itself: the same logged losses, and after one step the same parameters."""
    plain, batched = (make_model(flag, **variant) for flag in (False, True))
    for model in (plain, batched):
        th.manual_seed(5)
        np.random.seed(5)
        model.train(gradient_steps=1, batch_size=64)
    assert_states_close(per_critic(batched.policy.state_dict()), plain.policy.state_dict(), rtol=1e-5, atol=1e-6)
    for model in (plain, batched):
        th.manual_seed(6)
        np.random.seed(6)
        model.train(gradient_steps=4, batch_size=64)
    logged = [model.logger.name_to_value for model in (plain, batched)]
    for key in ("train/critic_loss", "train/actor_loss", "train/actor_q"):
        th.testing.assert_close(logged[1][key], logged[0][key], rtol=1e-3, atol=1e-5, msg=key)


def test_stacked_linear_draws_as_separate_linears() -> None:
    """Initialisation: copy j of a StackedLinear is what the j-th of n fresh nn.Linear would be."""
    th.manual_seed(0)
    stacked = StackedLinear(3, 5, 4)
    th.manual_seed(0)
    separate = [nn.Linear(5, 4) for _ in range(3)]
    for j, linear in enumerate(separate):
        assert th.equal(stacked.weight[j], linear.weight) and stacked.bias is not None
        assert th.equal(stacked.bias[j], linear.bias)
    bound = 1 / math.sqrt(5)
    assert stacked.weight.abs().max() <= bound and stacked.bias.abs().max() <= bound


@pytest.mark.parametrize("gated", [False, True])
@pytest.mark.parametrize("n_layers", [1, 2])
def test_stacked_encoder_is_each_encoder(gated: bool, n_layers: int) -> None:
    th.manual_seed(0)
    settings = TransformerSettings(d_model=16, n_heads=4, n_layers=n_layers, ff_dim=24, gated=gated)
    encoders = [ref.TrXLIEncoder(4, 5, settings).double() for _ in range(3)]
    stacked = TrXLIEncoder(4, 5, settings, n_stack=3).double()
    states = [encoder.state_dict() for encoder in encoders]
    stacked.load_state_dict({name: th.stack([state[name] for state in states]) for name in states[0]})
    tokens = th.randn(6, 5, 4, dtype=th.float64)
    expected = th.stack([encoder(tokens) for encoder in encoders])
    th.testing.assert_close(stacked(tokens), expected, rtol=1e-10, atol=1e-10)


def test_a_per_critic_checkpoint_loads_into_the_batched_layout(tmp_path: pathlib.Path) -> None:
    """A model saved with 0.2.0's layouts (per-critic modules, the actor's encoder unstacked) loads, optimizers included."""
    plain = make_model(False, n_critics=3)
    plain.train(gradient_steps=4, batch_size=32)
    plain.save(tmp_path / "old.zip")
    # As 0.2.0 saved it: this version's policy class, the reference's layouts.
    loaded = CONTHER.load(
        tmp_path / "old.zip", env=make_env(3), device="cpu", custom_objects={"policy_class": TransformerTD3Policy}
    )
    assert type(loaded.policy) is TransformerTD3Policy and isinstance(loaded.critic, ContextCritic)
    assert_states_close(per_critic(loaded.policy.state_dict()), plain.policy.state_dict(), rtol=0, atol=0)
    # Adam's moments, stacked as the parameters are
    plain_state = plain.critic.optimizer.state_dict()["state"]
    stacked_state = loaded.critic.optimizer.state_dict()["state"]
    assert len(stacked_state) == len(list(loaded.critic.parameters()))
    first_weight = next(
        index for index, (name, _) in enumerate(loaded.critic.named_parameters()) if name == "q_heads.0.weight"
    )
    plain_index = [name for name, _ in plain.critic.named_parameters()].index
    expected = th.stack([plain_state[plain_index(f"qf{j}.0.weight")]["exp_avg"] for j in range(3)])
    assert th.equal(stacked_state[first_weight]["exp_avg"], expected)
    obs = {key: th.as_tensor(value) for key, value in sample(plain, 16).observations.items()}
    for a, b in zip(loaded.critic(obs, th.zeros(16, 2)), plain.critic(obs, th.zeros(16, 2)), strict=True):
        th.testing.assert_close(a, b)
    # The actor's moments, shaped as its encoder's parameters now are (a stack of one)
    actor_state = loaded.actor.optimizer.state_dict()["state"]
    for index, (name, param) in enumerate(loaded.actor.named_parameters()):
        assert actor_state[index]["exp_avg"].shape == param.shape, name
    assert th.equal(loaded.actor(obs), plain.actor(obs))
    # and trains on from there (the buffer is not saved)
    loaded.replay_buffer, loaded._logger = plain.replay_buffer, plain.logger
    loaded.train(gradient_steps=2, batch_size=32)


def test_batched_policy_pickles_and_rebuilds() -> None:
    policy = make_model(True, gated=True).policy
    assert isinstance(policy, TransformerTD3Policy)
    copy = pickle.loads(pickle.dumps(policy))
    for (name, a), b in zip(policy.state_dict().items(), copy.state_dict().values(), strict=True):
        assert th.equal(a, b), name
    rebuilt = TransformerTD3Policy(**policy._get_constructor_parameters())
    assert "batched_critics" not in policy._get_constructor_parameters() and isinstance(rebuilt.critic, ContextCritic)
    rebuilt.load_state_dict(policy.state_dict())


def test_batched_critics_is_accepted_ignored_and_deprecated() -> None:
    """0.3.0's switch: either value builds the one model there is, with a DeprecationWarning naming it."""
    th.manual_seed(0)
    expected = make_model(True).policy.state_dict()
    for value in (False, True):
        th.manual_seed(0)
        with pytest.warns(DeprecationWarning, match=r"batched_critics is ignored.*drop it"):
            model = make_model(True, batched_critics=value)
        assert isinstance(model.critic, ContextCritic)
        for name, tensor in model.policy.state_dict().items():
            assert th.equal(tensor, expected[name]), name


def test_the_last_blocks_key_bias_gets_exactly_no_gradient() -> None:
    """q . b_k is the same for every key, so the softmax drops it: the fast path does not compute it at all."""
    model = make_model(True, n_layers=2)
    losses(model)
    d, checked = SMALL["d_model"], []
    for name, p in model.policy.named_parameters():
        if name.endswith("blocks.1.qkv.bias") and name.startswith(("actor.", "critic.")):
            checked.append(name)
            assert p.grad is not None
            key_rows = p.grad[..., d : 2 * d]
            assert th.count_nonzero(key_rows) == 0, name
            assert th.count_nonzero(p.grad[..., :d]) > 0  # the query and value biases do learn
    assert len(checked) == 2  # the actor's encoder and the critics' (stacked)
