"""Context Transformer policies for SB3's SAC and sb3-contrib's TQC: a squashed Gaussian actor and per-network encoders."""

from __future__ import annotations

from sb3_contrib.tqc.policies import TQCPolicy
from stable_baselines3.sac.policies import SACPolicy

from sb3_conther.policies import ContextCritic, ContextPolicyMixin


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

    Its arguments are ``ContextPolicyMixin``'s: the spaces, the schedule, ``net_arch`` (default
    ``[256, 256, 256]``, as for TD3), the optimizer (fused Adam by default), the transformer's settings
    by name, and SB3's ``SACPolicy`` arguments (``use_sde`` must be False).
    """

    critic: ContextCritic  # type: ignore[assignment]
    critic_target: ContextCritic  # type: ignore[assignment]


# make_critic returns a ContextCritic(n_quantiles=...), not sb3-contrib's Critic (an encoder per network).
class TransformerTQCPolicy(ContextPolicyMixin, TQCPolicy):  # type: ignore[misc]
    """
    Context Transformer policy for TQC (alias ``"ContextTransformerPolicy"`` once ``sb3_conther`` is imported).

    As ``TransformerSACPolicy``, with TQC's quantile critics: each of the ``n_critics`` networks has its
    own encoder and a head of ``n_quantiles`` outputs (``ContextCritic(n_quantiles=...)``), and
    ``forward`` returns TQC's (batch, n_critics, n_quantiles) tensor. gSDE is not supported.

    Its arguments are ``ContextPolicyMixin``'s, with sb3-contrib's ``TQCPolicy`` arguments
    (``n_quantiles``: quantiles per critic network; ``use_sde`` must be False).
    """

    critic: ContextCritic  # type: ignore[assignment]
    critic_target: ContextCritic  # type: ignore[assignment]
