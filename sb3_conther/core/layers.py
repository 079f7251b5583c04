"""
Transformer layers for CONTHER: TrXL-I blocks (optionally GTrXL-gated) over a context window.

Every layer holds ``n_stack`` independent copies of its parameters on a leading axis, and its
activations carry the same axis, (n_stack, ...): the actor's encoder is a stack of one, the critics'
one stack of ``n_critics``, evaluated together by one batched matmul per layer. The number of copies
is read from the parameters at each call, so a slice of every parameter
(``torch.func.functional_call`` with ``p[:1]``) evaluates a subset of the copies.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

from sb3_conther import legacy
from sb3_conther.core.wrappers import check_goal_space, window_len_of


@dataclass(frozen=True)
class TransformerSettings:
    """
    The context Transformer's settings: one name, one default and one check for every module that reads them.

    :param d_model: Width of the residual stream (token embedding size).
    :param n_heads: Number of attention heads; must divide ``d_model``.
    :param n_layers: Number of TrXL-I blocks per encoder.
    :param ff_dim: Hidden width of each block's feed-forward sub-layer.
    :param gated: Use GTrXL's GRU gates instead of TrXL-I's residual adds.
    :param gate_bias: Initial update-gate bias of the GRU gates (GTrXL uses 2).
    :param concat_last_step: Append the raw last-step token to the encoding (CONTHER-v1; False is v0).
    """

    d_model: int = 64
    n_heads: int = 2
    n_layers: int = 1
    ff_dim: int = 128
    gated: bool = False
    gate_bias: float = 2.0
    concat_last_step: bool = True

    def __post_init__(self) -> None:
        for name in ("d_model", "n_heads", "n_layers", "ff_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"The transformer setting {name} must be a positive int, got {value!r}.")
        if self.d_model % self.n_heads != 0:
            raise ValueError(
                f"d_model ({self.d_model}) must be a multiple of n_heads ({self.n_heads}): each head reads "
                f"d_model / n_heads features; change one of them."
            )

    @classmethod
    def from_kwargs(
        cls, kwargs: dict[str, Any], what: str, others: tuple[str, Collection[str]] | None = None
    ) -> TransformerSettings:
        """
        The settings named in ``kwargs``, the others at their defaults. An unknown name is a TypeError naming ``what``
        and the closest accepted keyword, among these settings and ``others``: (who takes them, their names), the
        upstream policy's arguments.
        """
        names = [field.name for field in dataclasses.fields(cls)]
        unknown = sorted(set(kwargs) - set(names))
        if unknown:
            owner, accepted = others if others is not None else ("", ())
            candidates = {name: "a transformer setting" for name in names} | {
                name: f"an argument of {owner}" for name in accepted
            }
            hints = []
            for key in unknown:
                close = difflib.get_close_matches(key, list(candidates), n=1, cutoff=0.6)
                hints.append(f"{key!r} (did you mean {close[0]!r}, {candidates[close[0]]}?)" if close else repr(key))
            upstream = f"; {owner} takes {sorted(accepted)}" if owner else ""
            raise TypeError(
                f"{what} got unknown keyword(s) in policy_kwargs: {'; '.join(hints)}. The transformer settings are "
                f"{names} (sb3_conther.TransformerSettings){upstream}."
            )
        return cls(**kwargs)

    def as_kwargs(self) -> dict[str, Any]:
        """The settings as keyword arguments, the inverse of ``from_kwargs`` (what a saved policy records)."""
        return dataclasses.asdict(self)


def one_query_attention(q: th.Tensor, k: th.Tensor, v: th.Tensor, n_heads: int) -> th.Tensor:
    """Multi-head attention of one query (..., 1, d_model) over (..., length, d_model), by broadcasting (no matmul)."""
    head_dim = q.shape[-1] // n_heads
    heads = (n_heads, head_dim)
    scores = (q * k).unflatten(-1, heads).sum(-1) * head_dim**-0.5  # (..., length, n_heads)
    weights = scores.softmax(dim=-2).unsqueeze(-1)
    return (weights * v.unflatten(-1, heads)).sum(-3).flatten(-2).unsqueeze(-2)


def last_token_attention(h: th.Tensor, weight: th.Tensor, bias: th.Tensor, n_heads: int) -> th.Tensor:
    """
    Multi-head attention of the last token over all tokens, for ``n_stack`` stacked blocks at once.

    ``attention(q, k, v)`` with ``q, k, v = h @ weight.T + bias`` (q of the last token only), without
    projecting every token's key and value: per head h,

    - ``q_h . (W_k,h x + b_k,h) = (W_k,h^T q_h) . x + q_h . b_k,h``: the query is pulled back through
      the key projection once; the second term is the same for every token, so the softmax drops it
      (the key bias's gradient is exactly zero, as in any attention);
    - ``sum_l w_l (W_v,h x_l + b_v,h) = W_v,h (sum_l w_l x_l) + b_v,h``: the tokens are averaged
      first, and the average alone is projected.

    That is 2 x d_model^2 multiply-adds per sample instead of 2 x length x d_model^2, for the same
    outputs and gradients to float rounding. ``h`` is (n_stack, batch, length, d_model), ``weight``
    (n_stack, 3 d_model, d_model) and ``bias`` (n_stack, 3 d_model); the output is (n_stack, batch, 1, d_model).
    """
    n_stack, batch, length, d_model = h.shape
    head_dim = d_model // n_heads
    scale = head_dim**-0.5
    w_q, w_k, w_v = weight.chunk(3, dim=1)  # (n_stack, d_model, d_model) each
    b_q, _, b_v = bias.chunk(3, dim=1)  # (n_stack, d_model) each; the key bias cancels in the softmax
    q = th.baddbmm(b_q.unsqueeze(1), h[:, :, -1], w_q.transpose(1, 2))  # (n_stack, batch, d_model)
    # Per (copy, head) products as one bmm each: rows n_stack * n_heads, each of batch x head_dim.
    q_heads = q.view(n_stack, batch, n_heads, head_dim).transpose(1, 2).reshape(n_stack * n_heads, batch, head_dim)
    pulled = th.bmm(q_heads, w_k.reshape(n_stack * n_heads, head_dim, d_model)) * scale  # (n_stack*H, batch, d)
    tokens = h.reshape(n_stack * batch, length, d_model)
    # Sample-major (n_stack * batch, H, d), read transposed, rather than a (d, H)-contiguous right-hand
    # side: the layout the CPU kernels handle best for these small products.
    by_sample = pulled.view(n_stack, n_heads, batch, d_model).transpose(1, 2).reshape(n_stack * batch, n_heads, d_model)
    weights = th.bmm(tokens, by_sample.transpose(1, 2)).softmax(dim=1)  # (n_stack * batch, length, H)
    averaged = th.bmm(weights.transpose(1, 2), tokens)  # (n_stack * batch, H, d)
    averaged = averaged.view(n_stack, batch, n_heads, d_model).transpose(1, 2).reshape(n_stack * n_heads, batch, d_model)
    values = th.bmm(averaged, w_v.reshape(n_stack * n_heads, head_dim, d_model).transpose(1, 2))  # (n_stack*H, batch, hd)
    values = values.view(n_stack, n_heads, batch, head_dim).transpose(1, 2).reshape(n_stack, batch, d_model)
    return (values + b_v.unsqueeze(1)).unsqueeze(2)


def stacked_linear(x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None = None) -> th.Tensor:
    """
    ``out[j] = x[j] @ weight[j].T + bias[j]`` in one batched matmul.

    :param x: Inputs, shape (n, ..., in_features); a stride-0 ``expand`` of one shared input is fine.
    :param weight: Stacked weights, shape (n, out_features, in_features).
    :param bias: Stacked biases, shape (n, out_features), or None.
    """
    transposed, flat = weight.transpose(1, 2), x.dim() == 3  # flat, the common case: no reshapes
    rows = x if flat else x.reshape(x.shape[0], -1, x.shape[-1])
    out = th.bmm(rows, transposed) if bias is None else th.baddbmm(bias.unsqueeze(1), rows, transposed)
    return out if flat else out.view(*x.shape[:-1], weight.shape[1])


class StackedLinear(nn.Module):
    """``n_stack`` independent ``nn.Linear``, weights (n_stack, out, in); a stack of one draws what ``nn.Linear`` draws."""

    def __init__(self, n_stack: int, in_features: int, out_features: int, bias: bool = True) -> None:
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(th.empty(n_stack, out_features, in_features))
        self.bias = nn.Parameter(th.empty(n_stack, out_features)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Copy by copy, weight then bias, as n separate nn.Linear would draw them.
        for j in range(self.weight.shape[0]):
            nn.init.kaiming_uniform_(self.weight[j], a=math.sqrt(5))
            if self.bias is not None:
                bound = 1 / math.sqrt(self.in_features) if self.in_features > 0 else 0.0
                nn.init.uniform_(self.bias[j], -bound, bound)

    def forward(self, x: th.Tensor) -> th.Tensor:
        weight, bias = self.weight, self.bias
        # A stack of one goes through F.linear: the kernel, so the float results, of a plain nn.Linear.
        if weight.shape[0] == 1:  # squeeze rather than [0]: its backward is a view too, not a copy
            return F.linear(x.squeeze(0), weight.squeeze(0), None if bias is None else bias.squeeze(0)).unsqueeze(0)
        return stacked_linear(x, weight, bias)


class StackedLayerNorm(nn.Module):
    """``n_stack`` independent ``nn.LayerNorm(d_model, eps)``, each through ``F.layer_norm`` with its fused affine map."""

    def __init__(self, n_stack: int, d_model: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.d_model = d_model
        self.eps = eps
        self.weight = nn.Parameter(th.ones(n_stack, d_model))
        self.bias = nn.Parameter(th.zeros(n_stack, d_model))

    def forward(self, x: th.Tensor) -> th.Tensor:
        if self.weight.shape[0] == 1:  # a stack of one: views, without the copies of unbind and stack
            return F.layer_norm(x.squeeze(0), (self.d_model,), self.weight.squeeze(0), self.bias.squeeze(0), self.eps)[None]
        rows = zip(x.unbind(0), self.weight.unbind(0), self.bias.unbind(0), strict=True)
        return th.stack([F.layer_norm(row, (self.d_model,), weight, bias, self.eps) for row, weight, bias in rows])


class GRUGate(nn.Module):
    """
    GRU-type gate of GTrXL (Parisotto et al. 2020, eq. 4), used in place of the residual add; ``n_stack`` copies.

    ``g(x, y)`` mixes the residual stream ``x`` with the sub-layer output ``y``; the update gate is
    shifted by ``-gate_bias``, so that ``g(x, y)`` starts close to ``x``.

    :param d_model: Width of the residual stream.
    :param gate_bias: Initial value of the (learned) update-gate bias b_g; the paper recommends 2.
    :param n_stack: Number of independent copies.
    """

    def __init__(self, d_model: int, gate_bias: float = 2.0, n_stack: int = 1) -> None:
        super().__init__()
        # W_r, W_z, W_g act on y; U_r, U_z on x; U_g on r * x. Fused where they share an input.
        self.w_y = StackedLinear(n_stack, d_model, 3 * d_model, bias=False)
        self.u_rz = StackedLinear(n_stack, d_model, 2 * d_model, bias=False)
        self.u_g = StackedLinear(n_stack, d_model, d_model, bias=False)
        self.gate_bias = nn.Parameter(th.full((n_stack, d_model), float(gate_bias)))

    def forward(self, x: th.Tensor, y: th.Tensor) -> th.Tensor:
        wr_y, wz_y, wg_y = self.w_y(y).chunk(3, dim=-1)
        ur_x, uz_x = self.u_rz(x).chunk(2, dim=-1)
        reset = th.sigmoid(wr_y + ur_x)
        shape = (x.shape[0],) + (1,) * (x.dim() - 2) + (x.shape[-1],)
        update = th.sigmoid(wz_y + uz_x - self.gate_bias.view(shape))
        candidate = th.tanh(wg_y + self.u_g(reset * x))
        return (1.0 - update) * x + update * candidate


class TrXLIBlock(nn.Module):
    """
    One TrXL-I block (Parisotto et al. 2020, "identity map reordering"), in ``n_stack`` independent copies.

    ``x = x + relu(MHA(LN(x)))``, then ``x = x + relu(FF(LN(x)))``; with ``gated=True`` the two adds
    become GTrXL's GRU gates. No dropout: TD3's targets run in eval mode, the online networks in train mode.

    :param settings: Sizes and gating.
    :param n_stack: Number of independent copies.
    """

    def __init__(self, settings: TransformerSettings, n_stack: int = 1) -> None:
        super().__init__()
        d_model, n_heads, ff_dim = settings.d_model, settings.n_heads, settings.ff_dim
        self.d_model = d_model
        self.n_heads = n_heads
        self.norm_attn = StackedLayerNorm(n_stack, d_model)
        self.qkv = StackedLinear(n_stack, d_model, 3 * d_model)  # fused Q, K, V projection
        self.out = StackedLinear(n_stack, d_model, d_model)
        self.norm_ff = StackedLayerNorm(n_stack, d_model)
        self.ff = nn.Sequential(StackedLinear(n_stack, d_model, ff_dim), nn.ReLU(), StackedLinear(n_stack, ff_dim, d_model))
        self.gate_attn: GRUGate | None = GRUGate(d_model, settings.gate_bias, n_stack) if settings.gated else None
        self.gate_ff: GRUGate | None = GRUGate(d_model, settings.gate_bias, n_stack) if settings.gated else None

    def _attention(self, q: th.Tensor, k: th.Tensor, v: th.Tensor) -> th.Tensor:
        """Multi-head scaled dot-product attention, (n_stack, batch, length, d_model) in and out."""
        if q.shape[-2] == 1:
            return one_query_attention(q, k, v, self.n_heads)
        shape = q.shape
        # (n_stack * batch, n_heads, length, head_dim): the copies are independent, like samples
        q, k, v = (t.flatten(0, 1).unflatten(-1, (self.n_heads, -1)).transpose(1, 2) for t in (q, k, v))
        return F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(shape)

    def forward(self, x: th.Tensor, last_only: bool = False) -> th.Tensor:
        """
        Tokens (n_stack, batch, length, d_model) in and out; ``last_only`` returns ``forward(x)[:, :, -1:]``,
        its queries, output projection and feed-forward computed for that token alone.
        """
        h = self.norm_attn(x)
        if last_only:
            assert self.qkv.bias is not None
            attended, x = last_token_attention(h, self.qkv.weight, self.qkv.bias, self.n_heads), x[:, :, -1:]
        else:
            attended = self._attention(*self.qkv(h).chunk(3, dim=-1))
        y = F.relu(self.out(attended))
        x = x + y if self.gate_attn is None else self.gate_attn(x, y)
        y = F.relu(self.ff(self.norm_ff(x)))
        return x + y if self.gate_ff is None else self.gate_ff(x, y)


class TrXLIEncoder(nn.Module):
    """
    Token projection, learned positional embeddings and TrXL-I blocks, in ``n_stack`` independent copies.

    Only the last token is read, so the last block runs in its ``last_only`` mode. A state dict without
    the stack axis (the actor's, saved by sb3_conther 0.3.0 and older) loads into a stack of one
    (``sb3_conther.legacy.add_stack_axis``).

    :param token_dim: Size of one token (one step of the window).
    :param window_len: Number of tokens (K+1).
    :param settings: Sizes, depth and gating.
    :param n_stack: Number of independent copies.
    """

    def __init__(self, token_dim: int, window_len: int, settings: TransformerSettings | None = None, n_stack: int = 1) -> None:
        super().__init__()
        settings = TransformerSettings() if settings is None else settings
        self.settings = settings
        self.token_dim = token_dim
        self.window_len = window_len
        self.d_model = settings.d_model
        self.token_proj = StackedLinear(n_stack, token_dim, settings.d_model)
        self.pos_embedding = nn.Parameter(th.zeros(n_stack, window_len, settings.d_model))
        nn.init.normal_(self.pos_embedding, std=0.02)
        self.blocks = nn.ModuleList(TrXLIBlock(settings, n_stack) for _ in range(settings.n_layers))
        self.register_load_state_dict_pre_hook(legacy.add_stack_axis)

    def forward(self, tokens: th.Tensor) -> th.Tensor:
        """Each copy's encoding (n_stack, batch, d_model) of the last of ``tokens`` (batch, window_len, token_dim)."""
        n_stack = self.pos_embedding.shape[0]
        x = self.token_proj(tokens.unsqueeze(0).expand(n_stack, *tokens.shape)) + self.pos_embedding.unsqueeze(1)
        for index, block in enumerate(self.blocks, start=1 - len(self.blocks)):
            x = block(x, last_only=index == 0)
        return x[:, :, -1]


def window_shape(observation_space: spaces.Space, what: str = "ContextTransformerExtractor") -> tuple[int, int, int]:
    """(window_len, obs_dim, goal_dim) of a goal-env Dict space; one without a window is a window of one."""
    space = check_goal_space(observation_space, what=f"{what}'s observation space")
    obs_space, goal_space = space.spaces["observation"], space.spaces["desired_goal"]
    if not isinstance(obs_space, spaces.Box) or not isinstance(goal_space, spaces.Box):
        raise ValueError(f"{what} needs Box spaces for 'observation' and 'desired_goal', got {obs_space} and {goal_space}.")
    shapes = {"observation": obs_space.shape, "desired_goal": goal_space.shape}
    if any(len(shape) not in (1, 2) for shape in shapes.values()) or len(obs_space.shape) != len(goal_space.shape):
        raise ValueError(
            f"{what} needs 'observation' and 'desired_goal' both of shape (dim,) (no window) or both (K+1, dim) "
            f"(a ContextWindowWrapper window), got {shapes}."
        )
    if window_len_of(space) is None:  # the one definition of a window (sb3_conther.core.wrappers)
        return 1, obs_space.shape[0], goal_space.shape[0]
    if obs_space.shape[0] != goal_space.shape[0]:
        raise ValueError(
            f"{what}: the window of 'observation' has {obs_space.shape[0]} steps but that of 'desired_goal' has "
            f"{goal_space.shape[0]}; both must have context_len + 1 steps (wrap the env in one ContextWindowWrapper)."
        )
    return obs_space.shape[0], obs_space.shape[1], goal_space.shape[1]


def goal_tokens(observations: dict[str, th.Tensor]) -> th.Tensor:
    """The tokens ``cat(observation, desired_goal)``, (batch, window_len, token_dim), of a batch, windowed or not."""
    tokens = th.cat([observations["observation"], observations["desired_goal"]], dim=-1)
    return tokens.unsqueeze(1) if tokens.dim() == 2 else tokens


class ContextTransformerExtractor(BaseFeaturesExtractor):
    """
    Context Transformer features extractor (CONTHER, section II-C).

    The tokens are the window's steps ``cat(observation, desired_goal)`` (``achieved_goal`` is not
    read); the output is the TrXL-I encoding of the last token, followed, with ``concat_last_step``
    (CONTHER-v1), by the raw last-step token. Under ``ContextWindowWrapper(past_actions=True)`` each
    step's observation ends with the action taken before it, so every token and the raw last-step
    token hold that action too.

    Paper: https://arxiv.org/abs/2503.15895

    :param observation_space: Goal-env Dict space, windowed by ``ContextWindowWrapper`` or not (a window of one).
    :param settings: The transformer's settings.
    """

    def __init__(self, observation_space: spaces.Dict, settings: TransformerSettings | None = None) -> None:
        settings = TransformerSettings() if settings is None else settings
        window_len, obs_dim, goal_dim = window_shape(observation_space)
        token_dim = obs_dim + goal_dim
        super().__init__(observation_space, features_dim=settings.d_model + (token_dim if settings.concat_last_step else 0))
        self.settings = settings
        self.window_len = window_len
        self.token_dim = token_dim
        self.concat_last_step = settings.concat_last_step
        self.encoder = TrXLIEncoder(token_dim, window_len, settings)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:  # type: ignore[override]
        tokens = goal_tokens(observations)
        encoded = self.encoder(tokens).squeeze(0)
        return th.cat([encoded, tokens[:, -1]], dim=-1) if self.concat_last_step else encoded
