"""
Context Transformer policies: an actor and critics that each read the context window through TrXL-I.

The parts that do not depend on the algorithm live here once: ``ContextCritic`` (one encoder per
Q-network, TD3/SAC's twin Q-values or TQC's quantiles), its stacked form ``BatchedContextCritic`` and
``ContextPolicyMixin`` (settings, checks, critic construction, saving). ``TransformerTD3Policy`` is the
TD3 / CONTHER policy; the SAC and TQC ones are in ``sb3_conther.sac_policies``.
"""

from __future__ import annotations

import copy
import re
import sys
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from sb3_conther.buffers import check_replay_buffer_class
from sb3_conther.torch_layers import (
    ContextTransformerExtractor,
    StackedLinear,
    StackedTrXLIEncoder,
    TransformerSettings,
    goal_tokens,
    stacked_linear,
)
from sb3_conther.wrappers import check_goal_space

POLICY_ALIAS = "ContextTransformerPolicy"


def actor_reads(actions: th.Tensor) -> bool:
    """
    Whether a critic ``forward`` on ``actions`` is an actor loss's: the actions carry a gradient.

    SAC's and sb3-contrib TQC's ``train`` read the critic through ``forward`` with the actor's actions
    and step only the actor's optimizer on that loss; the critic's parameter gradients it computes
    are zeroed before the next critic step. Those of the heads cost little, but an encoder's are a
    whole transformer backward, so the critics encode such a batch under ``no_grad``. The values and
    the actor's gradient are the same: the features enter the heads the same way, and the actions
    join after the encoder. The critic loss (buffer actions) and the targets (``no_grad``) are not
    affected. Set ``ContextCritic.detach_encoders_for_actor = False`` for gradients of the encoders
    from such a loss.
    """
    return actions.requires_grad


class ContextCritic(BaseModel):
    """
    Critics with one context encoder per Q-network (CONTHER, section II-C), for TD3, SAC and TQC.

    Q_j reads the window through its own ``features_extractors[j]`` and its own head ``qf{j}``. The action
    joins after the encoder, at the head's input: ``Q_j(s, a) = head_j(cat(encoder_j(s), a))``, so the
    actor's gradient reaches ``a`` even when the encoders run under ``no_grad`` (``q1_forward``,
    ``all_q_forward``).

    One class serves SB3's two critic interfaces, which differ in the head's width and in what
    ``forward`` returns: with ``n_quantiles=None`` it is ``ContinuousCritic``'s (TD3, SAC: one value per
    head, a tuple of (batch, 1) tensors); with ``n_quantiles=N`` it is sb3-contrib TQC's ``Critic``
    (N quantiles per head, one (batch, n_critics, N) tensor, and ``quantiles_total``). It subclasses
    neither: both hold one features extractor for all heads, which a subclass would have to delete
    again; as sb3-contrib's own ``Critic(BaseModel)`` does, the heads are built here directly.
    Modules are registered in ``ContinuousCritic``'s order (heads, then encoders), with its names
    (``qf{j}``): state dicts and optimizer states saved by sb3_conther 0.1.0 load unchanged.

    :param observation_space: Observation space.
    :param action_space: Action space.
    :param net_arch: Hidden layer sizes of each Q head.
    :param features_extractors: One features extractor per Q-network (``n_critics`` distinct modules).
    :param features_dim: Output size of each features extractor.
    :param activation_fn: Activation function of the heads.
    :param normalize_images: Whether to divide image observations by 255.
    :param n_critics: Number of Q-networks.
    :param share_features_extractor: Must be False: each Q has its own encoder, none is the actor's.
    :param n_quantiles: None for one Q-value per network (TD3, SAC), or TQC's number of quantiles per network.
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
        if share_features_extractor:
            raise ValueError(
                f"{type(self).__name__} gives every Q-network its own encoder; pass share_features_extractor=False."
            )
        if len(features_extractors) != n_critics:
            raise ValueError(
                f"{type(self).__name__} needs one features extractor per critic: got {len(features_extractors)} "
                f"for n_critics={n_critics}."
            )
        if n_quantiles is not None and n_quantiles < 1:
            raise ValueError(f"n_quantiles must be >= 1 (TQC's quantiles per critic) or None, got {n_quantiles}.")
        super().__init__(observation_space, action_space, normalize_images=normalize_images)
        # BaseModel sets features_extractor = None; there is none to share, so there is no such attribute.
        del self.features_extractor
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
        self._finish_layout()

    def _finish_layout(self) -> None:
        """Called at the end of ``__init__``: a subclass that changes how the critics are stored does it here."""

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


#: A per-critic key of ``ContextCritic``'s state: Q_j's encoder parameter or Q_j's head parameter.
_PLAIN_CRITIC_KEY = re.compile(r"(?:features_extractors\.(\d+)\.encoder|qf(\d+))\.(.+)")
_STACKED_CRITIC_KEY = re.compile(r"(encoders|q_heads)\.(.+)")


def stack_critic_state(state: dict[str, Any], prefix: str = "") -> bool:
    """
    Turn ``ContextCritic``'s per-critic entries of ``state`` into ``BatchedContextCritic``'s stacked ones, in place.

    ``features_extractors.{j}.encoder.NAME`` becomes row j of ``encoders.NAME`` and ``qf{j}.NAME`` row j
    of ``q_heads.NAME``; other entries stay.

    :param state: A state dict (the critic's, or one holding it under ``prefix``).
    :param prefix: The critic's prefix in ``state`` (``"critic."`` in a policy's state dict).
    :return: Whether any entry was converted.
    """
    rows: dict[str, dict[int, th.Tensor]] = {}
    for key in [key for key in state if key.startswith(prefix)]:
        match = _PLAIN_CRITIC_KEY.fullmatch(key[len(prefix) :])
        if match is not None:
            encoder_j, head_j, name = match.groups()
            stacked = f"{prefix}encoders.{name}" if encoder_j is not None else f"{prefix}q_heads.{name}"
            rows.setdefault(stacked, {})[int(encoder_j if encoder_j is not None else head_j)] = state.pop(key)
    for stacked, by_critic in rows.items():
        state[stacked] = th.stack([by_critic[j] for j in range(len(by_critic))])
    return bool(rows)


def plain_critic_key(stacked: str, j: int) -> str:
    """
    The ``ContextCritic`` name of critic j's row of a ``BatchedContextCritic`` parameter.

    :param stacked: A stacked name, ``encoders.NAME`` or ``q_heads.NAME``.
    :param j: Index of the critic.
    :return: ``features_extractors.{j}.encoder.NAME`` or ``qf{j}.NAME``.
    """
    match = _STACKED_CRITIC_KEY.fullmatch(stacked)
    if match is None:
        raise KeyError(f"{stacked!r} is not a stacked critic parameter (encoders.* or q_heads.*).")
    part, name = match.groups()
    return f"features_extractors.{j}.encoder.{name}" if part == "encoders" else f"qf{j}.{name}"


def unstack_critic_state(state: dict[str, Any], prefix: str = "") -> bool:
    """
    Turn ``BatchedContextCritic``'s stacked entries of ``state`` into ``ContextCritic``'s per-critic ones, in place.

    The inverse of ``stack_critic_state``.

    :param state: A state dict (the critic's, or one holding it under ``prefix``).
    :param prefix: The critic's prefix in ``state``.
    :return: Whether any entry was converted.
    """
    converted = False
    for key in [key for key in state if key.startswith(prefix)]:
        if _STACKED_CRITIC_KEY.fullmatch(key[len(prefix) :]) is not None:
            for j, row in enumerate(state.pop(key).unbind(0)):
                state[prefix + plain_critic_key(key[len(prefix) :], j)] = row.clone()
            converted = True
    return converted


class BatchedContextCritic(ContextCritic):
    """
    ``ContextCritic`` with its ``n_critics`` encoders and heads evaluated together, one batched matmul per layer.

    The critics stay independent: Q_j's parameters are row j of stacked tensors (``encoders.*`` and
    ``q_heads.*``, each of shape (n_critics, ...); ``critic_parameters(j)``), initialised by the very
    draws ``ContextCritic`` makes (the per-critic modules are built, then stacked), so that both layouts
    give the same model from the same seed. A state dict of the per-critic layout loads into this one
    (``stack_critic_state``), and so does the critic optimizer's state.

    The actor-loss passes (``all_q_forward``, ``q1_forward``) read the critic's parameters detached:
    the actor's gradient reaches the actions only, and no gradient of the critic's own parameters,
    which TD3 would discard, is computed; and the first head layer is split by input columns, so the
    critic loss computes no gradient for the shared last-step and action columns. Both save matmul
    work, and one batched call per layer saves operator calls (``benchmarks/update.py --compare-plain``
    measures the difference).

    Its arguments are ``ContextCritic``'s (the extractors must be ``ContextTransformerExtractor``, and the
    heads' activations without parameters); it takes the modules ``ContextCritic`` builds and stacks them.
    """

    def _finish_layout(self) -> None:
        n_critics = self.n_critics
        extractor = self.features_extractors[0]
        if not isinstance(extractor, ContextTransformerExtractor):
            raise TypeError(
                f"BatchedContextCritic stacks ContextTransformerExtractor encoders, got {type(extractor)}; "
                "pass batched_critics=False to the policy for other extractors."
            )
        self.concat_last_step = extractor.concat_last_step
        # Stacked modules of the same sizes, on the meta device: no memory, no random draws; the
        # per-critic parameters are then moved in (load_state_dict with assign=True).
        head = self.q_networks[0]
        assert isinstance(head, nn.Sequential)
        with th.device("meta"):
            encoders = StackedTrXLIEncoder.like(extractor.encoder, n_critics)
            q_heads = nn.Sequential(*(self._stacked_like(layer, n_critics) for layer in head))
        state = self.state_dict()
        # The per-critic layout's parameter names and shapes, in its order: its optimizer states load too.
        self._plain_parameters = [(name, param.shape) for name, param in self.named_parameters()]
        for j in range(n_critics):
            delattr(self, f"qf{j}")
        del self.features_extractors, self.q_networks
        self.encoders = encoders
        self.q_heads = q_heads
        stack_critic_state(state)
        self.load_state_dict(state, assign=True)
        self.register_load_state_dict_pre_hook(self._stack_plain_state)

    @staticmethod
    def _stacked_like(layer: nn.Module, n_critics: int) -> nn.Module:
        if isinstance(layer, nn.Linear):
            return StackedLinear(n_critics, layer.in_features, layer.out_features, bias=layer.bias is not None)
        if any(True for _ in layer.parameters()):
            raise ValueError(f"BatchedContextCritic takes head activations without parameters, got {layer}.")
        return copy.deepcopy(layer)

    @staticmethod
    def _stack_plain_state(module: nn.Module, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        # load_state_dict pre-hook: checkpoints of the per-critic layout (all saved before batched_critics) load.
        stack_critic_state(state_dict, prefix)

    def load_plain_optimizer_state(self, optimizer: th.optim.Optimizer, state_dict: dict[str, Any]) -> dict[str, Any]:
        """
        Optimizer ``load_state_dict`` pre-hook: an optimizer state saved for the per-critic layout, stacked.

        Per-parameter state tensors (Adam's moments) of the critics' rows are stacked as the parameters
        are; other entries (Adam's step count) are taken from the first critic's, all critics' being equal.
        A state of any other layout is returned as it is.

        :param optimizer: The critic's optimizer (over ``self.parameters()``).
        :param state_dict: The state to load.
        :return: ``state_dict``, or its stacked conversion when it was saved for the per-critic layout.
        """
        groups = state_dict["param_groups"]
        saved = [index for group in groups for index in group["params"]]
        if len(groups) != 1 or len(saved) != len(self._plain_parameters):
            return state_dict
        # The layout shows in the moments' shapes (the stacked ones have a leading critic axis).
        for index, (_, shape) in zip(saved, self._plain_parameters, strict=True):
            for value in state_dict["state"].get(index, {}).values():
                if isinstance(value, th.Tensor) and value.dim() > 0 and value.shape != shape:
                    return state_dict
        position = {name: index for (name, _), index in zip(self._plain_parameters, saved, strict=True)}
        state: dict[int, dict[str, Any]] = {}
        names = [name for name, _ in self.named_parameters()]
        for new_index, name in enumerate(names):
            rows = [state_dict["state"].get(position[plain_critic_key(name, j)]) for j in range(self.n_critics)]
            if any(row is None for row in rows):
                continue
            state[new_index] = {
                key: th.stack([row[key] for row in rows])  # type: ignore[index]
                if isinstance(value, th.Tensor) and value.dim() > 0
                else value
                for key, value in rows[0].items()  # type: ignore[union-attr]
            }
        return {"state": state, "param_groups": [{**groups[0], "params": list(range(len(names)))}]}

    def critic_parameters(self, j: int) -> dict[str, th.Tensor]:
        """
        Q_j's parameters, named as in ``ContextCritic``: views of row j of the stacked tensors.

        :param j: Index of the critic.
        :return: Parameter name (``features_extractors.{j}.encoder.*``, ``qf{j}.*``) to tensor.
        """
        return {plain_critic_key(name, j): param[j] for name, param in self.named_parameters()}

    def _encode(self, obs: PyTorchObs, critics: slice) -> tuple[th.Tensor, th.Tensor | None]:
        """
        The selected critics' encodings (n, batch, d_model), and the raw last-step token (batch, token_dim) for v1.
        """
        assert isinstance(obs, dict)
        tokens = goal_tokens(self._preprocess(obs))  # type: ignore[arg-type]
        if critics == slice(None):
            encoded = self.encoders(tokens)
        else:
            rows = {name: param[critics] for name, param in self.encoders.named_parameters()}
            encoded = th.func.functional_call(self.encoders, rows, (tokens,))
        return encoded, tokens[:, -1] if self.concat_last_step else None

    def _q_values(
        self, encoded: th.Tensor, last_step: th.Tensor | None, actions: th.Tensor, critics: slice, frozen: bool
    ) -> th.Tensor:
        """
        The selected heads on ``cat(encoded, last_step, actions)``, shape (n, batch, 1).

        The first layer is split by its input columns instead of reading a concatenation: the columns
        that all critics share (last step, actions) go through one batched matmul of the shared input,
        and backward computes no gradient for inputs that need none (the last step and the actions in
        the critic loss; everything but the actions with ``frozen``).

        :param frozen: Read the heads' parameters detached: the gradient reaches the actions only.
        """
        first = self.q_heads[0]
        assert isinstance(first, StackedLinear) and first.bias is not None
        weight, bias = first.weight[critics], first.bias[critics]
        if frozen:
            weight, bias = weight.detach(), bias.detach()
        n_critics, d_model, action_dim = weight.shape[0], encoded.shape[-1], actions.shape[-1]

        def shared(inputs: th.Tensor, columns: th.Tensor, bias: th.Tensor | None = None) -> th.Tensor:
            return stacked_linear(inputs.expand(n_critics, *inputs.shape), columns, bias)

        if frozen:
            with th.no_grad():
                x = th.baddbmm(bias.unsqueeze(1), encoded, weight[..., :d_model].transpose(1, 2))
                if last_step is not None:
                    x += shared(last_step, weight[..., d_model:-action_dim])
            x = x + shared(actions, weight[..., -action_dim:])
        else:
            inputs = actions if last_step is None else th.cat([last_step, actions], dim=-1)
            # In place on the fresh output of the shared part, whose backward does not read it.
            x = shared(inputs, weight[..., d_model:], bias).baddbmm_(encoded, weight[..., :d_model].transpose(1, 2))
        every = critics == slice(None)
        for layer in list(self.q_heads)[1:]:
            if isinstance(layer, StackedLinear):
                layer_weight = layer.weight if every else layer.weight[critics]
                layer_bias = layer.bias if every or layer.bias is None else layer.bias[critics]
                if frozen:
                    layer_weight = layer_weight.detach()
                    layer_bias = None if layer_bias is None else layer_bias.detach()
                x = stacked_linear(x, layer_weight, layer_bias)
            elif type(layer) is nn.ReLU:
                # In place: x is a fresh layer output that no backward reads.
                x = x.relu_()
            else:
                x = layer(x)
        return x

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> Any:
        every = slice(None)
        with th.set_grad_enabled(self._encoders_need_grad(actions)):
            encoded, last_step = self._encode(obs, every)
        return self._outputs(self._q_values(encoded, last_step, actions, every, frozen=False).unbind(0))

    def all_q_forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """
        Every Q-value with the critic frozen, for the actor loss (gradient flows through ``actions`` only).

        :param obs: Observation.
        :param actions: Actions, typically the actor's.
        :return: One (batch, 1) tensor per critic.
        """
        every = slice(None)
        with th.no_grad():
            encoded, last_step = self._encode(obs, every)
        return tuple(self._q_values(encoded, last_step, actions, every, frozen=True).unbind(0))

    def q1_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        first = slice(0, 1)
        with th.no_grad():
            encoded, last_step = self._encode(obs, first)
        return self._q_values(encoded, last_step, actions, first, frozen=True)[0]


def _algorithm_being_set_up(depth: int = 8) -> Any:
    """
    The SB3 algorithm whose ``_setup_model`` is building this policy, if one is (else None).

    ``OffPolicyAlgorithm._setup_model`` chooses the replay buffer class and then builds the policy,
    passing it only spaces and a schedule; no hook lies between the two. A windowed space under SB3's
    plain HerReplayBuffer would otherwise fail at the first gradient step, inside
    ``HerReplayBuffer.sample`` (for SB3's TD3 and SAC and sb3-contrib's TQC alike: CONTHER checks in
    its own ``_setup_model``). So the policy looks up the few frames to the algorithm that is
    constructing it and checks its buffer class there, before any env step is taken.
    """
    from stable_baselines3.common.base_class import BaseAlgorithm

    frame = sys._getframe(1)
    for _ in range(depth):
        frame = frame.f_back  # type: ignore[assignment]
        if frame is None:
            return None
        owner = frame.f_locals.get("self")
        if isinstance(owner, BaseAlgorithm):
            return owner
    return None


class ContextPolicyMixin(BasePolicy):
    """
    What the context window changes in an SB3 actor-critic policy, written once for TD3, SAC and TQC.

    SB3's ``TD3Policy``, ``SACPolicy`` and sb3-contrib's ``TQCPolicy`` build their actor (and actor
    target) in ``_build`` through ``make_features_extractor``, so setting ``features_extractor_class``
    gives every actor its own ``ContextTransformerExtractor`` with no change to the actor classes.
    Their critics are the part that differs (one extractor for all Q-networks upstream): this mixin,
    placed before the upstream policy in the bases, replaces ``make_critic`` with one that builds a
    ``ContextCritic`` with an encoder per Q-network, and adds the settings to what is saved. The
    upstream ``__init__`` signatures differ (gSDE, quantiles), so each concrete policy keeps its own
    ``__init__`` and hands its context arguments to ``_context_arguments``.
    """

    settings: TransformerSettings
    batched_critics: bool
    critic_kwargs: dict[str, Any]

    def _context_arguments(
        self,
        observation_space: spaces.Space,
        optimizer_class: type[th.optim.Optimizer],
        optimizer_kwargs: dict[str, Any] | None,
        share_features_extractor: bool,
        batched_critics: bool,
        transformer: dict[str, Any],
    ) -> dict[str, Any]:
        """
        Check the context arguments, record them, and return the upstream policy's keyword arguments they set.

        Runs before ``nn.Module.__init__`` (plain attributes only).

        :param observation_space: The policy's observation space (a goal-env Dict, windowed or not).
        :param optimizer_class: The optimizer class.
        :param optimizer_kwargs: The optimizer's keyword arguments.
        :param share_features_extractor: Must be False.
        :param batched_critics: Stack the critics (``BatchedContextCritic``) or not (``ContextCritic``).
        :param transformer: The transformer settings by name (``TransformerSettings``' fields).
        :return: ``features_extractor_class``, ``features_extractor_kwargs``, ``optimizer_kwargs``,
            ``share_features_extractor`` for the upstream ``__init__``.
        """
        name = type(self).__name__
        check_goal_space(observation_space, what=f"{name}'s observation space")
        if share_features_extractor:
            raise ValueError(
                f"{name} does not share encoders: the actor and each critic have their own "
                "(CONTHER, section II-C); pass share_features_extractor=False."
            )
        self.settings = TransformerSettings.from_kwargs(transformer, what=name)
        self.batched_critics = batched_critics
        algorithm = _algorithm_being_set_up()
        if algorithm is not None:
            check_replay_buffer_class(getattr(algorithm, "replay_buffer_class", None), observation_space)
        if optimizer_class is th.optim.Adam and not {"fused", "foreach"} & set(optimizer_kwargs or {}):
            # One fused kernel for all parameters instead of Adam's per-tensor Python loop: the same
            # update to float rounding, in fewer operator calls.
            optimizer_kwargs = {**(optimizer_kwargs or {}), "fused": True}
        return dict(
            features_extractor_class=ContextTransformerExtractor,
            features_extractor_kwargs=dict(settings=self.settings),
            optimizer_kwargs=optimizer_kwargs,
            share_features_extractor=False,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        # The extractor is fixed; its settings are recorded as the policy's own (flat) arguments.
        data.pop("features_extractor_class", None)
        data.pop("features_extractor_kwargs", None)
        data.update(self.settings.as_kwargs(), batched_critics=self.batched_critics)
        return data

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)  # type: ignore[misc]  # the upstream policy's, next in the bases
        critic = self.critic  # type: ignore[has-type]
        if isinstance(critic, BatchedContextCritic):
            # Saved optimizer states of the per-critic layout load into the stacked one.
            critic.optimizer.register_load_state_dict_pre_hook(critic.load_plain_optimizer_state)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContextCritic:
        """
        A critic with an encoder of its own per Q-network (and the upstream policy's critic arguments).

        :param features_extractor: Must be None: no encoder is shared.
        :return: A ``BatchedContextCritic`` (``batched_critics=True``) or a ``ContextCritic``.
        """
        if features_extractor is not None:
            raise ValueError(f"{type(self).__name__}'s critic builds its own encoders; it takes no shared features extractor.")
        critic_kwargs: dict[str, Any] = dict(self.critic_kwargs)
        extractors = [self.make_features_extractor() for _ in range(int(critic_kwargs["n_critics"]))]
        critic_kwargs.update(features_extractors=extractors, features_dim=extractors[0].features_dim)
        critic_class = BatchedContextCritic if self.batched_critics else ContextCritic
        return critic_class(**critic_kwargs).to(self.device)


# ContextCritic is not a ContinuousCritic (it has an encoder per network): make_critic returns another type.
class TransformerTD3Policy(ContextPolicyMixin, TD3Policy):  # type: ignore[misc]
    """
    Context Transformer policy for TD3 and CONTHER (CONTHER, section II-C).

    Each step of the window becomes a token ``cat(observation, desired_goal)``; a TrXL-I encoder
    (``ContextTransformerExtractor``) reads the window and its last-token output, followed by the raw
    last-step token when ``concat_last_step`` is True (CONTHER-v1; False is v0), feeds a fully connected
    head. The actor has one encoder and a tanh head; the critic has one encoder and one head per
    Q-value, with the action joining at the head's input. A Dict space without a window is a window of
    one, which gives the paper's TD3 and TD3+HER baselines the same architecture.

    Paper: https://arxiv.org/abs/2503.15895

    :param observation_space: Goal-env Dict space (from ``ContextWindowWrapper`` or not).
    :param action_space: Action space.
    :param lr_schedule: Learning rate schedule (could be constant).
    :param net_arch: Hidden layer sizes of the heads, a list or ``dict(pi=[...], qf=[...])``; the paper's
        heads have depth three, hence ``[256, 256, 256]`` by default.
    :param activation_fn: Activation function of the heads.
    :param normalize_images: Whether to divide image observations by 255 (unused: goal spaces are vectors).
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default.
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, for the optimizer.
        With Adam and neither ``fused`` nor ``foreach`` given, ``fused=True`` is added.
    :param n_critics: Number of Q-values, each with its own encoder and head.
    :param share_features_extractor: Must be False: the actor and each Q have their own encoder.
    :param batched_critics: Evaluate the critics' encoders and heads as stacked modules, one batched
        matmul per layer for all Q-values (``BatchedContextCritic``); False keeps one module per Q-value
        (``ContextCritic``). The same model from the same seed and the same updates to float rounding;
        the batched one also reads the critic frozen in the actor loss, and takes fewer operator calls
        (``benchmarks/update.py --compare-plain`` times both).
    :param transformer: The transformer's settings by name, ``sb3_conther.TransformerSettings``' fields:
        ``d_model`` (64), ``n_heads`` (2), ``n_layers`` (1), ``ff_dim`` (128), ``gated`` (False),
        ``gate_bias`` (2.0), ``concat_last_step`` (True: v1; False: v0).
    """

    critic: ContextCritic  # type: ignore[assignment]
    critic_target: ContextCritic  # type: ignore[assignment]

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        batched_critics: bool = True,
        **transformer: Any,
    ) -> None:
        context = self._context_arguments(
            observation_space, optimizer_class, optimizer_kwargs, share_features_extractor, batched_critics, transformer
        )
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[256, 256, 256] if net_arch is None else net_arch,
            activation_fn=activation_fn,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            n_critics=n_critics,
            **context,
        )


def register_policy_aliases() -> None:
    """
    Make ``"ContextTransformerPolicy"`` name the context policy of SB3's TD3, DDPG and SAC and sb3-contrib's TQC.

    Called when ``sb3_conther`` is imported; ``CONTHER`` carries the alias in its own ``policy_aliases``.
    """
    from sb3_contrib import TQC
    from stable_baselines3 import DDPG, SAC, TD3

    from sb3_conther.sac_policies import TransformerSACPolicy, TransformerTQCPolicy

    for algo in (TD3, DDPG):
        algo.policy_aliases[POLICY_ALIAS] = TransformerTD3Policy
    SAC.policy_aliases[POLICY_ALIAS] = TransformerSACPolicy
    TQC.policy_aliases[POLICY_ALIAS] = TransformerTQCPolicy
