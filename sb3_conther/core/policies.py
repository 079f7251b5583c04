"""
Context Transformer policies for TD3 / CONTHER, SAC and TQC: an actor and critics that each read the
context window through TrXL-I. ``ContextCritic`` and ``ContextPolicyMixin`` hold all that the
algorithms share.
"""

from __future__ import annotations

import copy
import functools
import inspect
from typing import Any

import torch as th
from gymnasium import spaces
from sb3_contrib import TQC
from sb3_contrib.tqc.policies import TQCPolicy
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from sb3_conther import legacy
from sb3_conther.core.layers import (
    ContextTransformerExtractor,
    StackedLinear,
    TransformerSettings,
    TrXLIEncoder,
    goal_tokens,
    stacked_linear,
)
from sb3_conther.core.wrappers import check_goal_space

POLICY_ALIAS = "ContextTransformerPolicy"


def actor_reads(actions: th.Tensor) -> bool:
    """
    Whether a critic ``forward`` on ``actions`` is an actor loss's: the actions carry a gradient.

    SAC's and TQC's ``train`` read the critic through ``forward`` with the actor's actions and step
    only the actor on that loss, so the critic's gradients would be discarded; an encoder's are a whole
    transformer backward, so the critics encode such a batch under ``no_grad``. The values and the
    actor's gradient are the same, since the actions join after the encoder. Set
    ``ContextCritic.detach_encoders_for_actor = False`` for the encoders' gradients from such a loss.
    """
    return actions.requires_grad


def _stacked_like(layer: nn.Module, n_critics: int) -> nn.Module:
    """A stack of ``n_critics`` copies of one head layer (parameters on the meta device when built there)."""
    if isinstance(layer, nn.Linear):
        return StackedLinear(n_critics, layer.in_features, layer.out_features, bias=layer.bias is not None)
    if any(True for _ in layer.parameters()):
        raise ValueError(f"ContextCritic takes head activations without parameters, got {layer}.")
    return copy.deepcopy(layer)


class ContextCritic(BaseModel):
    """
    Critics with one context encoder per Q-network (CONTHER, section II-C), for TD3, SAC and TQC.

    ``Q_j(s, a) = head_j(cat(encoder_j(s), a))``: the action joins after the encoder, so the actor's
    gradient reaches ``a`` even when the encoders run under ``no_grad``. Q_j's parameters are row j of
    stacked tensors (``encoders.*``, a ``TrXLIEncoder`` of ``n_stack=n_critics``, and ``q_heads.*``),
    one batched matmul per layer for all critics. Each row is drawn as a separate network draws it
    (one extractor and one ``create_mlp`` head per critic, then stacked), so a seed gives the critics
    of sb3_conther 0.2.0's one module per critic, whose state dicts and optimizer states load here.

    The actor-loss passes (``all_q_forward``, ``q1_forward``) read the critic's parameters detached,
    and the first head layer is split by input columns, so that no gradient the loss discards is computed.
    With ``n_quantiles=None`` this is SB3's ``ContinuousCritic`` interface (TD3, SAC: a tuple of
    (batch, 1) tensors), with ``n_quantiles=N`` sb3-contrib TQC's ``Critic`` (one (batch, n_critics, N)
    tensor, and ``quantiles_total``). It subclasses neither, whose one shared extractor it would have
    to delete again; like TQC's ``Critic(BaseModel)``, it builds its heads itself.

    :param net_arch: Hidden layer sizes of each Q head.
    :param features_extractors: One ``ContextTransformerExtractor`` per Q-network, moved into the stack.
    :param features_dim: Output size of each features extractor.
    :param activation_fn: Activation function of the heads (a module without parameters).
    :param n_critics: Number of Q-networks.
    :param share_features_extractor: Must be False: each Q has its own encoder.
    :param n_quantiles: None for one Q-value per network (TD3, SAC), or TQC's quantiles per network.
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
        if not all(isinstance(extractor, ContextTransformerExtractor) for extractor in features_extractors):
            raise TypeError(f"{type(self).__name__} stacks ContextTransformerExtractor encoders, got {features_extractors}.")
        if n_quantiles is not None and n_quantiles < 1:
            raise ValueError(f"n_quantiles must be >= 1 (TQC's quantiles per critic) or None, got {n_quantiles}.")
        super().__init__(observation_space, action_space, normalize_images=normalize_images)
        self.share_features_extractor = False
        self.n_critics = n_critics
        self.n_quantiles = n_quantiles
        # TQC's train() reads these two: all quantiles, and (through n_critics) how many it drops.
        self.quantiles_total = n_critics * (1 if n_quantiles is None else n_quantiles)
        extractor: ContextTransformerExtractor = features_extractors[0]  # type: ignore[assignment]
        self.concat_last_step = extractor.concat_last_step
        # Each critic's head drawn after all the encoders, as 0.2.0's per-critic modules were.
        action_dim = get_action_dim(action_space)
        sizes = (features_dim + action_dim, n_quantiles or 1, net_arch, activation_fn)
        heads = [nn.Sequential(*create_mlp(*sizes)) for _ in range(n_critics)]
        # Stacks built on the meta device (no memory, no draws), then filled: row j from critic j.
        with th.device("meta"):
            self.encoders = TrXLIEncoder(extractor.token_dim, extractor.window_len, extractor.settings, n_critics)
            self.q_heads = nn.Sequential(*(_stacked_like(layer, n_critics) for layer in heads[0]))
        # Stacks of one joined, plain layers stacked.
        encoders = [module.encoder.state_dict() for module in features_extractors]  # type: ignore[union-attr]
        self.encoders.load_state_dict({name: th.cat([state[name] for state in encoders]) for name in encoders[0]}, assign=True)
        layers = [head.state_dict() for head in heads]
        self.q_heads.load_state_dict({name: th.stack([state[name] for state in layers]) for name in layers[0]}, assign=True)
        self.register_load_state_dict_pre_hook(legacy.stack_critic_state_hook)

    #: In ``forward``, encode under ``no_grad`` when the actions carry a gradient (see :func:`actor_reads`).
    detach_encoders_for_actor: bool = True

    def _encode(self, obs: PyTorchObs, critics: slice) -> tuple[th.Tensor, th.Tensor | None]:
        """The selected critics' encodings (n, batch, d_model), and the raw last-step token (batch, token_dim) for v1."""
        assert isinstance(obs, dict)
        preprocessed = preprocess_obs(obs, self.observation_space, normalize_images=self.normalize_images)
        tokens = goal_tokens(preprocessed)  # type: ignore[arg-type]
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
        The selected heads on ``cat(encoded, last_step, actions)``, shape (n, batch, width).

        The first layer is split by its input columns: the shared ones (last step, actions) go through
        one batched matmul of the shared input, and backward computes no gradient for inputs that need
        none. ``frozen`` reads the heads' parameters detached: the gradient reaches the actions only.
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
        with th.set_grad_enabled(th.is_grad_enabled() and not (self.detach_encoders_for_actor and actor_reads(actions))):
            encoded, last_step = self._encode(obs, every)
        q_values = self._q_values(encoded, last_step, actions, every, frozen=False).unbind(0)
        return q_values if self.n_quantiles is None else th.stack(q_values, dim=1)

    def _frozen_q(self, obs: PyTorchObs, actions: th.Tensor, critics: slice) -> th.Tensor:
        """The selected critics' values (n, batch, width) for the actor loss: the gradient reaches ``actions`` only."""
        with th.no_grad():
            encoded, last_step = self._encode(obs, critics)
        return self._q_values(encoded, last_step, actions, critics, frozen=True)

    def all_q_forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """Every critic's (batch, 1) value for the actor loss, the gradient flowing through ``actions`` only."""
        return tuple(self._frozen_q(obs, actions, slice(None)).unbind(0))

    def q1_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        return self._frozen_q(obs, actions, slice(0, 1))[0]


class ContextPolicyMixin(BasePolicy):
    """
    What the context window changes in an SB3 actor-critic policy, written once for TD3, SAC and TQC.

    The upstream policies build every actor through ``make_features_extractor``, so setting
    ``features_extractor_class`` gives each its own ``ContextTransformerExtractor``. This mixin, placed
    before the upstream policy in the bases, replaces ``make_critic`` with one that builds a
    ``ContextCritic`` (an encoder per Q-network; hence the subclasses' ``type: ignore[misc]``), saves
    the settings, and hands the upstream ``__init__`` every argument it declares, so that no policy
    repeats its signature.

    :param observation_space: Goal-env Dict space (from ``ContextWindowWrapper`` or not: a window of one).
    :param action_space: Action space.
    :param lr_schedule: Learning rate schedule (could be constant).
    :param net_arch: Hidden layer sizes of the heads, a list or ``dict(pi=[...], qf=[...])``; by default
        ``[256, 256, 256]``, the paper's depth of three.
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default.
    :param optimizer_kwargs: The optimizer's keyword arguments but the learning rate; Adam gets ``fused=True``
        unless ``fused`` or ``foreach`` is given.
    :param share_features_extractor: Must be False: the actor and each Q have their own encoder.
    :param kwargs: The upstream policy's other arguments (``n_critics``, TQC's ``n_quantiles``, ...; ``use_sde``
        must be False), and ``sb3_conther.TransformerSettings``' fields by name (``d_model``, ``n_heads``,
        ``n_layers``, ``ff_dim``, ``gated``, ``gate_bias``, ``concat_last_step``). 0.3.0's
        ``batched_critics`` is accepted, ignored, with a DeprecationWarning.
    """

    settings: TransformerSettings
    critic_kwargs: dict[str, Any]
    critic: ContextCritic
    critic_target: ContextCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = False,
        **kwargs: Any,
    ) -> None:
        # Runs before nn.Module.__init__: plain attributes only.
        name = type(self).__name__
        mro = type(self).__mro__
        upstream = next(base for base in mro[mro.index(ContextPolicyMixin) + 1 :] if "__init__" in vars(base))
        fixed = {"features_extractor_class", "features_extractor_kwargs"}
        accepted = set(inspect.signature(vars(upstream)["__init__"]).parameters) - fixed
        transformer = {key: kwargs.pop(key) for key in list(kwargs) if key not in accepted}
        if kwargs.get("use_sde", False):
            raise ValueError(
                f"{name} does not support gSDE: its exploration noise is a function of the actor's latent features, "
                "and nobody has checked it with an encoder that reads a window. Pass use_sde=False (the default; "
                "with RL Zoo, drop use_sde from the hyperparameters)."
            )
        check_goal_space(observation_space, what=f"{name}'s observation space")
        if share_features_extractor:
            raise ValueError(
                f"{name} does not share encoders: the actor and each critic have their own "
                "(CONTHER, section II-C); pass share_features_extractor=False."
            )
        legacy.drop_batched_critics(transformer, name)
        # The keywords a user may give in policy_kwargs: the upstream policy's and this mixin's, less what the
        # algorithm itself passes (the spaces, the schedule).
        given_by_algorithm = {"self", "kwargs", "observation_space", "action_space", "lr_schedule"}
        keywords = (accepted | set(inspect.signature(ContextPolicyMixin.__init__).parameters)) - given_by_algorithm
        self.settings = TransformerSettings.from_kwargs(transformer, what=name, others=(upstream.__name__, keywords))
        if optimizer_class is th.optim.Adam and not {"fused", "foreach"} & set(optimizer_kwargs or {}):
            # One fused kernel for all parameters instead of a per-tensor loop: the same update to float rounding.
            optimizer_kwargs = {**(optimizer_kwargs or {}), "fused": True}
        super().__init__(  # type: ignore[call-arg]  # the upstream policy's, next in the bases
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[256, 256, 256] if net_arch is None else net_arch,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            features_extractor_class=ContextTransformerExtractor,
            features_extractor_kwargs=dict(settings=self.settings),
            share_features_extractor=False,
            **kwargs,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        # The extractor is fixed; its settings are recorded as the policy's own (flat) arguments.
        data.pop("features_extractor_class", None)
        data.pop("features_extractor_kwargs", None)
        data.update(self.settings.as_kwargs())
        return data

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)  # type: ignore[misc]  # the upstream policy's, next in the bases
        modules: list[nn.Module] = [self.actor, self.critic]  # type: ignore[list-item]
        for module in modules:
            # Optimizer states saved by older versions load into this version's layout.
            optimizer: th.optim.Optimizer = module.optimizer  # type: ignore[assignment]
            optimizer.register_load_state_dict_pre_hook(functools.partial(legacy.upgrade_optimizer_state, module))

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContextCritic:
        """A critic with an encoder per Q-network, drawn one after the other; ``features_extractor`` must be None."""
        if features_extractor is not None:
            raise ValueError(f"{type(self).__name__}'s critic builds its own encoders; it takes no shared features extractor.")
        critic_kwargs: dict[str, Any] = dict(self.critic_kwargs)
        extractors = [self.make_features_extractor() for _ in range(int(critic_kwargs["n_critics"]))]
        critic_kwargs.update(features_extractors=extractors, features_dim=extractors[0].features_dim)
        return ContextCritic(**critic_kwargs).to(self.device)


class TransformerTD3Policy(ContextPolicyMixin, TD3Policy):  # type: ignore[misc]
    """
    Context Transformer policy for TD3 and CONTHER (CONTHER, section II-C).

    A TrXL-I encoder (``ContextTransformerExtractor``) reads the window's tokens ``cat(observation,
    desired_goal)``; its last-token output, with the raw last-step token in CONTHER-v1, feeds a fully
    connected head. The actor has one encoder and a tanh head, each of the critic's Q-values its own
    encoder and head. A space without a window is a window of one: the paper's TD3 and TD3+HER
    baselines. The arguments are ``ContextPolicyMixin``'s, with SB3's ``TD3Policy`` ones.

    Paper: https://arxiv.org/abs/2503.15895
    """


class TransformerSACPolicy(ContextPolicyMixin, SACPolicy):  # type: ignore[misc]
    """
    Context Transformer policy for SAC (alias ``"ContextTransformerPolicy"`` once ``sb3_conther`` is imported).

    SAC's squashed Gaussian actor and ``ContextCritic`` critics, as in ``TransformerTD3Policy``; gSDE is
    not supported. A windowed space needs ``replay_buffer_class=ContextHerReplayBuffer`` (SB3's
    ``HerReplayBuffer`` is refused when training starts). The arguments are ``ContextPolicyMixin``'s,
    with SB3's ``SACPolicy`` ones.
    """


class TransformerTQCPolicy(ContextPolicyMixin, TQCPolicy):  # type: ignore[misc]
    """
    Context Transformer policy for TQC (alias ``"ContextTransformerPolicy"`` once ``sb3_conther`` is imported).

    As ``TransformerSACPolicy``, with quantile critics (``ContextCritic(n_quantiles=...)``). The arguments
    are ``ContextPolicyMixin``'s, with sb3-contrib's ``TQCPolicy`` ones.
    """


def register_policy_aliases() -> None:
    """Make ``"ContextTransformerPolicy"`` name the context policy of TD3, DDPG, SAC and TQC (``CONTHER`` has its own)."""
    register_aliases(POLICY_ALIAS, TransformerTD3Policy, TransformerSACPolicy, TransformerTQCPolicy)


def register_aliases(alias: str, td3: type[BasePolicy], sac: type[BasePolicy], tqc: type[BasePolicy]) -> None:
    """Make ``alias`` name ``td3`` on SB3's TD3 and DDPG, ``sac`` on SAC and ``tqc`` on sb3-contrib's TQC."""
    for algo, policy in ((TD3, td3), (DDPG, td3), (SAC, sac), (TQC, tqc)):
        algo.policy_aliases[alias] = policy
