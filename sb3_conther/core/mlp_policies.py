"""
MLP policies over a goal Dict, plain or windowed, with an optional LayerNorm after each hidden layer.

``"ContextMlpPolicy"`` is each algorithm's upstream ``MultiInputPolicy``, whose ``CombinedExtractor``
flattens every key: SB3's network on a plain goal Dict, frame stacking on a ``ContextWindowWrapper`` space.
``layer_norm=True`` puts a ``LayerNorm`` after every hidden linear layer of the actor and the critics, as
RLPD (Ball et al. 2023), DroQ (Hiraoka et al. 2022) and BRO (Nauman et al. 2024) do, between the layers
the upstream policy built (same initial weights), where ``create_mlp(..., post_linear_modules=[nn.LayerNorm])``
would put them.
"""

from __future__ import annotations

from typing import Any

from sb3_contrib.tqc.policies import MultiInputPolicy as TQCMultiInputPolicy
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import MultiInputPolicy as SACMultiInputPolicy
from stable_baselines3.td3.policies import MultiInputPolicy as TD3MultiInputPolicy
from torch import nn

from sb3_conther.core.policies import register_aliases
from sb3_conther.core.wrappers import check_goal_space

MLP_POLICY_ALIAS = "ContextMlpPolicy"


def with_layer_norm(mlp: nn.Sequential, output_layer: bool = True) -> nn.Sequential:
    """
    A new ``nn.Sequential`` of the same layers, with a ``LayerNorm`` after each hidden ``nn.Linear``.

    :param mlp: A stack of layers as SB3's ``create_mlp`` builds them.
    :param output_layer: Whether the last linear layer is an output layer (no norm); False for a trunk
        whose linear layers are all hidden (SAC's ``latent_pi``).
    """
    layers = list(mlp)
    linear = [i for i, layer in enumerate(layers) if isinstance(layer, nn.Linear)]
    hidden = set(linear[:-1] if output_layer else linear)
    stacked: list[nn.Module] = []
    for i, layer in enumerate(layers):
        stacked.append(layer)
        if i in hidden:
            assert isinstance(layer, nn.Linear)
            stacked.append(nn.LayerNorm(layer.out_features, device=layer.weight.device))
    return nn.Sequential(*stacked)


class MlpPolicyMixin(BasePolicy):
    """
    What ``ContextMlpPolicy`` adds to an upstream ``MultiInputPolicy`` (placed before it in the bases).

    ``_actor_trunk``: the actor's layers that get norms; ``_actor_trunk_has_output``: TD3's ``mu``, not SAC's ``latent_pi``.
    """

    layer_norm: bool
    _actor_trunk = "mu"
    _actor_trunk_has_output = True

    def __init__(self, observation_space: Any, action_space: Any, lr_schedule: Any, layer_norm: bool = False, **kwargs: Any):
        check_goal_space(observation_space, what=f"{type(self).__name__}'s observation space")
        if not isinstance(layer_norm, bool):
            raise TypeError(f"layer_norm is True or False (LayerNorm after each hidden layer or not), got {layer_norm!r}.")
        self.layer_norm = layer_norm  # before nn.Module.__init__: a plain attribute
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)  # type: ignore[call-arg]

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> Any:
        actor = super().make_actor(features_extractor)  # type: ignore[misc]
        if self.layer_norm:
            trunk = getattr(actor, self._actor_trunk)
            setattr(actor, self._actor_trunk, with_layer_norm(trunk, output_layer=self._actor_trunk_has_output))
        return actor

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> Any:
        critic: BaseModel = super().make_critic(features_extractor)  # type: ignore[misc]
        if self.layer_norm:  # SB3's ContinuousCritic and sb3-contrib's TQC Critic both hold q_networks
            networks: list[nn.Module] = critic.q_networks  # type: ignore[assignment]
            for j, q_net in enumerate(networks):
                assert isinstance(q_net, nn.Sequential)
                networks[j] = with_layer_norm(q_net)
                # Same name, same place in the module order: only the norms' entries are new in the state dict.
                critic.add_module(f"qf{j}", networks[j])
        return critic

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["layer_norm"] = self.layer_norm
        return data


class MlpTD3Policy(MlpPolicyMixin, TD3MultiInputPolicy):
    """
    ``"ContextMlpPolicy"`` for TD3, DDPG and CONTHER: SB3's TD3 ``MultiInputPolicy`` on a plain or windowed goal Dict.

    :param observation_space: Goal-env Dict space (from ``ContextWindowWrapper`` or not).
    :param action_space: Action space.
    :param lr_schedule: Learning rate schedule.
    :param layer_norm: A LayerNorm after each hidden layer of the actor and of every critic.
    :param kwargs: SB3's TD3 ``MultiInputPolicy`` arguments (``net_arch``, ``activation_fn``, ``n_critics``, ...).
    """


class MlpSACPolicy(MlpPolicyMixin, SACMultiInputPolicy):
    """``"ContextMlpPolicy"`` for SAC: SB3's SAC ``MultiInputPolicy``, with ``MlpTD3Policy``'s arguments."""

    _actor_trunk = "latent_pi"
    _actor_trunk_has_output = False


class MlpTQCPolicy(MlpPolicyMixin, TQCMultiInputPolicy):
    """``"ContextMlpPolicy"`` for TQC: sb3-contrib's TQC ``MultiInputPolicy``, with ``MlpTD3Policy``'s arguments."""

    _actor_trunk = "latent_pi"
    _actor_trunk_has_output = False


def register_mlp_policy_aliases() -> None:
    """Make ``"ContextMlpPolicy"`` name these policies on SB3's TD3, DDPG and SAC and sb3-contrib's TQC."""
    register_aliases(MLP_POLICY_ALIAS, MlpTD3Policy, MlpSACPolicy, MlpTQCPolicy)
