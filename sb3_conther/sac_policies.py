"""Context Transformer policies for SB3's SAC and sb3-contrib's TQC: a squashed Gaussian actor and per-network encoders."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from sb3_contrib.tqc.policies import TQCPolicy
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_conther.policies import ContextCritic, ContextPolicyMixin


def _check_no_sde(use_sde: bool, what: str) -> None:
    if use_sde:
        raise ValueError(
            f"{what} does not support gSDE: its exploration noise is a function of the actor's latent features, "
            "and nobody has checked it with an encoder that reads a window. Pass use_sde=False (the default; "
            "with RL Zoo, drop use_sde from the hyperparameters)."
        )


# make_critic returns a ContextCritic, not a ContinuousCritic (an encoder per network).
class TransformerSACPolicy(ContextPolicyMixin, SACPolicy):  # type: ignore[misc]
    """
    Context Transformer policy for SAC (alias ``"ContextTransformerPolicy"`` once ``sb3_conther`` is imported).

    The actor is SAC's squashed Gaussian (tanh of a diagonal Gaussian) reading the window through its own
    ``ContextTransformerExtractor``; each of the ``n_critics`` Q-networks has its own encoder and head,
    the action joining at the head's input (``ContextCritic``), as in ``TransformerTD3Policy``. gSDE
    (``use_sde=True``) is not supported. SAC's actor loss reads the critic through ``forward``; the
    critics then encode without gradients (``actor_reads``), which upstream's would compute and discard.

    A windowed space needs ``replay_buffer_class=ContextHerReplayBuffer``: SB3's ``HerReplayBuffer``
    cannot relabel windows, and the policy refuses it, with what to use, when the model is built.

    :param observation_space: Goal-env Dict space (from ``ContextWindowWrapper`` or not: a window of one).
    :param action_space: Action space.
    :param lr_schedule: Learning rate schedule (could be constant).
    :param net_arch: Hidden layer sizes of the heads, a list or ``dict(pi=[...], qf=[...])``;
        ``[256, 256, 256]`` by default, as for TD3.
    :param activation_fn: Activation function of the heads.
    :param use_sde: Must be False.
    :param log_std_init: Initial log standard deviation (gSDE only, unused).
    :param use_expln: gSDE only, unused.
    :param clip_mean: gSDE only, unused.
    :param normalize_images: Whether to divide image observations by 255 (unused: goal spaces are vectors).
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` (fused) by default.
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, for the optimizer.
    :param n_critics: Number of Q-networks, each with its own encoder and head.
    :param share_features_extractor: Must be False: the actor and each Q have their own encoder.
    :param batched_critics: Stack the critics' encoders and heads (``BatchedContextCritic``) or not.
    :param transformer: The transformer's settings by name (``sb3_conther.TransformerSettings``' fields).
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
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        batched_critics: bool = True,
        **transformer: Any,
    ) -> None:
        _check_no_sde(use_sde, type(self).__name__)
        context = self._context_arguments(
            observation_space, optimizer_class, optimizer_kwargs, share_features_extractor, batched_critics, transformer
        )
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[256, 256, 256] if net_arch is None else net_arch,
            activation_fn=activation_fn,
            use_sde=False,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            n_critics=n_critics,
            **context,
        )


# make_critic returns a ContextCritic(n_quantiles=...), not sb3-contrib's Critic (an encoder per network).
class TransformerTQCPolicy(ContextPolicyMixin, TQCPolicy):  # type: ignore[misc]
    """
    Context Transformer policy for TQC (alias ``"ContextTransformerPolicy"`` once ``sb3_conther`` is imported).

    As ``TransformerSACPolicy``, with TQC's quantile critics: each of the ``n_critics`` networks has its
    own encoder and a head of ``n_quantiles`` outputs (``ContextCritic(n_quantiles=...)``), and
    ``forward`` returns TQC's (batch, n_critics, n_quantiles) tensor. gSDE is not supported.

    :param observation_space: Goal-env Dict space (from ``ContextWindowWrapper`` or not: a window of one).
    :param action_space: Action space.
    :param lr_schedule: Learning rate schedule (could be constant).
    :param net_arch: Hidden layer sizes of the heads, a list or ``dict(pi=[...], qf=[...])``;
        ``[256, 256, 256]`` by default.
    :param activation_fn: Activation function of the heads.
    :param use_sde: Must be False.
    :param log_std_init: Initial log standard deviation (gSDE only, unused).
    :param use_expln: gSDE only, unused.
    :param clip_mean: gSDE only, unused.
    :param normalize_images: Whether to divide image observations by 255 (unused: goal spaces are vectors).
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` (fused) by default.
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, for the optimizer.
    :param n_quantiles: Number of quantiles per critic network.
    :param n_critics: Number of critic networks, each with its own encoder and head.
    :param share_features_extractor: Must be False: the actor and each critic have their own encoder.
    :param batched_critics: Stack the critics' encoders and heads (``BatchedContextCritic``) or not.
    :param transformer: The transformer's settings by name (``sb3_conther.TransformerSettings``' fields).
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
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_quantiles: int = 25,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        batched_critics: bool = True,
        **transformer: Any,
    ) -> None:
        _check_no_sde(use_sde, type(self).__name__)
        context = self._context_arguments(
            observation_space, optimizer_class, optimizer_kwargs, share_features_extractor, batched_critics, transformer
        )
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[256, 256, 256] if net_arch is None else net_arch,
            activation_fn=activation_fn,
            use_sde=False,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            n_quantiles=n_quantiles,
            n_critics=n_critics,
            **context,
        )
