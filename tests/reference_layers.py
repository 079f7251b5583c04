"""
The per-module reference of the context networks: sb3_conther 0.3.0's one module per encoder and per critic.

The package evaluates every encoder as a stack (``sb3_conther.core.layers``: the actor's a stack of
one, the critics' one stack of ``n_critics``). This module keeps the straightforward form that the
stack replaced, so that the tests can compare the package against it: ``GRUGate``, ``TrXLIBlock`` and
``TrXLIEncoder`` on plain ``nn.Linear`` and ``nn.LayerNorm`` (0.3.0's code for the actor),
``ReferenceExtractor`` around one of them, ``PerCriticContextCritic`` with one encoder and one head
per Q-network (0.2.0's critic, and 0.3.0's with ``batched_critics=False``), and the TD3, SAC and TQC
policies built from them. The same seed gives the same parameters in both; a stack of one computes the
reference's numbers bit for bit.

``to_package_layout`` and ``per_critic_layout`` convert state dicts (and gradients) between the two.
"""

from __future__ import annotations

import re
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn
from torch.nn import functional as F

from sb3_conther import legacy
from sb3_conther.core.layers import (
    TransformerSettings,
    goal_tokens,
    last_token_attention,
    one_query_attention,
    window_shape,
)
from sb3_conther.core.policies import (
    ContextCritic,
    TransformerSACPolicy,
    TransformerTD3Policy,
    TransformerTQCPolicy,
    actor_reads,
)


class GRUGate(nn.Module):
    """
    GRU-type gate of GTrXL (Parisotto et al. 2020, eq. 4), used in place of the residual add.

    ``g(x, y)`` mixes the residual stream ``x`` with the sub-layer output ``y``. The update gate is
    shifted by ``-gate_bias`` so that at initialisation ``g(x, y)`` is close to ``x`` (an identity map).

    :param d_model: Width of the residual stream.
    :param gate_bias: Initial value of the (learned) update-gate bias b_g; the paper recommends 2.
    """

    def __init__(self, d_model: int, gate_bias: float = 2.0) -> None:
        super().__init__()
        # W_r, W_z, W_g act on y; U_r, U_z on x; U_g on r * x. Fused where they share an input.
        self.w_y = nn.Linear(d_model, 3 * d_model, bias=False)
        self.u_rz = nn.Linear(d_model, 2 * d_model, bias=False)
        self.u_g = nn.Linear(d_model, d_model, bias=False)
        self.gate_bias = nn.Parameter(th.full((d_model,), float(gate_bias)))

    def forward(self, x: th.Tensor, y: th.Tensor) -> th.Tensor:
        wr_y, wz_y, wg_y = self.w_y(y).chunk(3, dim=-1)
        ur_x, uz_x = self.u_rz(x).chunk(2, dim=-1)
        reset = th.sigmoid(wr_y + ur_x)
        update = th.sigmoid(wz_y + uz_x - self.gate_bias)
        candidate = th.tanh(wg_y + self.u_g(reset * x))
        return (1.0 - update) * x + update * candidate


class TrXLIBlock(nn.Module):
    """
    One TrXL-I block (Parisotto et al. 2020, "identity map reordering").

    LayerNorm sits on each sub-layer's input only and a ReLU on each sub-layer's output, before the
    residual add: ``x = x + relu(MHA(LN(x)))``, then ``x = x + relu(FF(LN(x)))``. With ``gated=True``
    the two adds become GTrXL's GRU gates. No dropout: TD3's target networks run in eval mode and the
    online ones in train mode, so dropout would make them disagree.

    :param settings: Sizes and gating (``d_model``, ``n_heads``, ``ff_dim``, ``gated``, ``gate_bias``).
    """

    def __init__(self, settings: TransformerSettings) -> None:
        super().__init__()
        d_model, n_heads, ff_dim = settings.d_model, settings.n_heads, settings.ff_dim
        gated, gate_bias = settings.gated, settings.gate_bias
        self.d_model = d_model
        self.n_heads = n_heads
        self.head_dim = d_model // n_heads
        self.norm_attn = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model)  # fused Q, K, V projection
        self.out = nn.Linear(d_model, d_model)
        self.norm_ff = nn.LayerNorm(d_model)
        self.ff = nn.Sequential(nn.Linear(d_model, ff_dim), nn.ReLU(), nn.Linear(ff_dim, d_model))
        self.gate_attn: GRUGate | None = GRUGate(d_model, gate_bias) if gated else None
        self.gate_ff: GRUGate | None = GRUGate(d_model, gate_bias) if gated else None

    def _heads(self, x: th.Tensor) -> th.Tensor:
        # (batch, length, d_model) -> (batch, n_heads, length, head_dim)
        return x.unflatten(-1, (self.n_heads, self.head_dim)).transpose(1, 2)

    def _attention(self, q: th.Tensor, k: th.Tensor, v: th.Tensor) -> th.Tensor:
        """Multi-head scaled dot-product attention, (batch, length, d_model) in and out."""
        if q.shape[1] == 1:
            return one_query_attention(q, k, v, self.n_heads)
        attn = F.scaled_dot_product_attention(self._heads(q), self._heads(k), self._heads(v))
        return attn.transpose(1, 2).flatten(-2)

    def forward(self, x: th.Tensor, last_only: bool = False) -> th.Tensor:
        """
        :param x: Tokens, shape (batch, length, d_model).
        :param last_only: Return the last token only, shape (batch, 1, d_model). Keys and values still
            come from every token, so the result equals ``forward(x)[:, -1:]``, but queries, the output
            projection and the feed-forward run on one token instead of ``length``.
        :return: The transformed tokens.
        """
        h = self.norm_attn(x)
        if last_only:
            # The stacked form with a stack of one.
            weight, bias = self.qkv.weight.unsqueeze(0), self.qkv.bias.unsqueeze(0)
            attended, x = last_token_attention(h.unsqueeze(0), weight, bias, self.n_heads).squeeze(0), x[:, -1:]
        else:
            attended = self._attention(*self.qkv(h).chunk(3, dim=-1))
        y = F.relu(self.out(attended))
        x = x + y if self.gate_attn is None else self.gate_attn(x, y)
        y = F.relu(self.ff(self.norm_ff(x)))
        return x + y if self.gate_ff is None else self.gate_ff(x, y)


class TrXLIEncoder(nn.Module):
    """
    Token projection, learned positional embeddings and a stack of TrXL-I blocks; reads the last token.

    Only the last token is read, so the last block runs in its ``last_only`` mode: same output as the
    full stack, a fraction of the cost.

    :param token_dim: Size of one input token (one step of the window).
    :param window_len: Number of tokens (K+1).
    :param settings: Sizes, depth (``n_layers`` blocks) and gating; ``concat_last_step`` is not read here.
    """

    def __init__(self, token_dim: int, window_len: int, settings: TransformerSettings | None = None) -> None:
        super().__init__()
        settings = TransformerSettings() if settings is None else settings
        self.settings = settings
        self.window_len = window_len
        self.d_model = settings.d_model
        self.token_proj = nn.Linear(token_dim, settings.d_model)
        self.pos_embedding = nn.Parameter(th.zeros(window_len, settings.d_model))
        nn.init.normal_(self.pos_embedding, std=0.02)
        self.blocks = nn.ModuleList(TrXLIBlock(settings) for _ in range(settings.n_layers))

    def forward(self, tokens: th.Tensor) -> th.Tensor:
        """
        :param tokens: Shape (batch, window_len, token_dim), oldest step first.
        :return: The encoding of the last token, shape (batch, d_model).
        """
        x = self.token_proj(tokens) + self.pos_embedding
        last = len(self.blocks) - 1
        for index, block in enumerate(self.blocks):
            x = block(x, last_only=index == last)
        return x[:, -1]


class ReferenceExtractor(BaseFeaturesExtractor):
    """``ContextTransformerExtractor`` around the reference ``TrXLIEncoder`` (0.3.0's extractor)."""

    def __init__(self, observation_space: spaces.Dict, settings: TransformerSettings | None = None) -> None:
        settings = TransformerSettings() if settings is None else settings
        window_len, obs_dim, goal_dim = window_shape(observation_space)
        token_dim = obs_dim + goal_dim
        super().__init__(observation_space, features_dim=settings.d_model + (token_dim if settings.concat_last_step else 0))
        self.settings = settings
        self.window_len = window_len
        self.concat_last_step = settings.concat_last_step
        self.encoder = TrXLIEncoder(token_dim, window_len, settings)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:  # type: ignore[override]
        tokens = goal_tokens(observations)
        encoded = self.encoder(tokens)
        return th.cat([encoded, tokens[:, -1]], dim=-1) if self.concat_last_step else encoded


class PerCriticContextCritic(BaseModel):
    """
    0.2.0's critic: Q_j reads the window through its own ``features_extractors[j]`` and its own head ``qf{j}``.

    The package's ``ContextCritic`` without the stack: the same arguments, the same draws, the same
    values, each Q-network a module of its own (registered as SB3's ``ContinuousCritic`` does, heads
    then encoders: the layout of the state dicts and optimizer states of 0.1.0 and 0.2.0).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractors: list[BaseFeaturesExtractor],
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        n_quantiles: int | None = None,
    ) -> None:
        # The arguments are checked by the package's ContextCritic, which the policies build; this is its reference.
        super().__init__(observation_space, action_space, normalize_images=normalize_images)
        self.share_features_extractor = False
        self.n_critics = n_critics
        self.n_quantiles = n_quantiles
        # TQC's train() reads these two: all quantiles, and (through n_critics) how many it drops.
        self.quantiles_total = n_critics * (1 if n_quantiles is None else n_quantiles)
        action_dim = get_action_dim(action_space)
        self.q_networks: list[nn.Module] = []
        for j in range(n_critics):
            q_net = nn.Sequential(*create_mlp(features_dim + action_dim, n_quantiles or 1, net_arch, activation_fn))
            self.add_module(f"qf{j}", q_net)
            self.q_networks.append(q_net)
        self.features_extractors = nn.ModuleList(features_extractors)

    def _preprocess(self, obs: PyTorchObs) -> PyTorchObs:
        return preprocess_obs(obs, self.observation_space, normalize_images=self.normalize_images)

    def _outputs(self, q_values: tuple[th.Tensor, ...]) -> tuple[th.Tensor, ...] | th.Tensor:
        """Each network's (batch, width) output in the interface of the algorithm: a tuple, or TQC's stack."""
        return q_values if self.n_quantiles is None else th.stack(q_values, dim=1)

    #: In ``forward``, encode under ``no_grad`` when the actions carry a gradient (see :func:`actor_reads`).
    detach_encoders_for_actor: bool = True

    def _encoders_need_grad(self, actions: th.Tensor) -> bool:
        return th.is_grad_enabled() and not (self.detach_encoders_for_actor and actor_reads(actions))

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> Any:
        """
        :param obs: Observation.
        :param actions: Actions.
        :return: One (batch, 1) tensor per critic, or with ``n_quantiles`` one (batch, n_critics, n_quantiles).
        """
        obs = self._preprocess(obs)
        with th.set_grad_enabled(self._encoders_need_grad(actions)):
            features = [extractor(obs) for extractor in self.features_extractors]
        return self._outputs(
            tuple(q_net(th.cat([feat, actions], dim=1)) for feat, q_net in zip(features, self.q_networks, strict=True))
        )

    def all_q_forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """
        Every Q-value with the encoders under ``no_grad``, for the actor loss (gradient flows through ``actions``).

        :param obs: Observation.
        :param actions: Actions, typically the actor's.
        :return: One (batch, width) tensor per critic.
        """
        obs = self._preprocess(obs)
        with th.no_grad():
            features = [extractor(obs) for extractor in self.features_extractors]
        return tuple(q_net(th.cat([feat, actions], dim=1)) for feat, q_net in zip(features, self.q_networks, strict=True))

    def q1_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """
        The first critic's value with its encoder under ``no_grad`` (TD3's actor loss).

        :param obs: Observation.
        :param actions: Actions, typically the actor's.
        :return: Shape (batch, width).
        """
        with th.no_grad():
            features = self.features_extractors[0](self._preprocess(obs))
        return self.q_networks[0](th.cat([features, actions], dim=1))


class PerCriticMixin:
    """A context policy whose actor reads the reference extractor and whose critic is ``PerCriticContextCritic``."""

    observation_space: spaces.Space
    features_extractor_kwargs: dict[str, Any]
    critic_kwargs: dict[str, Any]
    device: th.device

    def make_features_extractor(self) -> ReferenceExtractor:
        return ReferenceExtractor(self.observation_space, **self.features_extractor_kwargs)  # type: ignore[arg-type]

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> PerCriticContextCritic:
        assert features_extractor is None
        kwargs = dict(self.critic_kwargs)
        extractors: list[BaseFeaturesExtractor] = [self.make_features_extractor() for _ in range(kwargs["n_critics"])]
        return PerCriticContextCritic(**kwargs, features_extractors=extractors, features_dim=extractors[0].features_dim).to(
            self.device
        )


class PerCriticTD3Policy(PerCriticMixin, TransformerTD3Policy):
    """``TransformerTD3Policy`` on the reference modules."""


class PerCriticSACPolicy(PerCriticMixin, TransformerSACPolicy):
    """``TransformerSACPolicy`` on the reference modules."""


class PerCriticTQCPolicy(PerCriticMixin, TransformerTQCPolicy):
    """``TransformerTQCPolicy`` on the reference modules."""


#: The actor's encoder entries (a stack of one in the package, without the stack axis in the reference).
_ACTOR_ENCODER = re.compile(r"actor(?:_target)?\.features_extractor\.encoder\..+")
_CRITICS = ("critic.", "critic_target.")


def to_package_layout(state: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    """A reference policy's state (or gradients), converted to the package's layout (a copy; not for a package state)."""
    state = {key: value.unsqueeze(0) if _ACTOR_ENCODER.fullmatch(key) else value for key, value in state.items()}
    for prefix in _CRITICS:
        legacy.stack_critic_state(state, prefix)
    return state


def per_critic_layout(state: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    """A package policy's state (or gradients), converted to the reference's layout (a copy; not for a reference state)."""
    converted: dict[str, th.Tensor] = {}
    for key, value in state.items():
        critic = next((prefix for prefix in _CRITICS if key.startswith(prefix)), None)
        if critic is not None and re.match(r"(encoders|q_heads)\.", key[len(critic) :]):
            for j, row in enumerate(value.unbind(0)):
                converted[critic + legacy.per_critic_key(key[len(critic) :], j)] = row.clone()
        else:
            converted[key] = value[0] if _ACTOR_ENCODER.fullmatch(key) else value
    return converted


def critic_rows(critic: nn.Module) -> list[dict[str, th.Tensor]]:
    """Each Q-network's own parameters, named as in the per-critic layout, for the package's critic or the reference's."""
    if isinstance(critic, ContextCritic):
        return [
            {legacy.per_critic_key(name, j): param[j] for name, param in critic.named_parameters()}
            for j in range(critic.n_critics)
        ]
    params = dict(critic.named_parameters())
    return [
        {name: p for name, p in params.items() if name.startswith((f"features_extractors.{j}.", f"qf{j}."))}
        for j in range(critic.n_critics)  # type: ignore[arg-type]
    ]
