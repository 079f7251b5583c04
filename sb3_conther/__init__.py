"""sb3_conther: CONTHER (TD3 + HER + a Transformer over the last K+1 steps) for Stable-Baselines3."""

from sb3_conther.buffers import ContextHerReplayBuffer, GoalStrategy
from sb3_conther.callbacks import EpochEvalCallback
from sb3_conther.conther import CONTHER
from sb3_conther.mlp_policies import MlpSACPolicy, MlpTD3Policy, MlpTQCPolicy, register_mlp_policy_aliases
from sb3_conther.policies import TransformerTD3Policy, register_policy_aliases
from sb3_conther.sac_policies import TransformerSACPolicy, TransformerTQCPolicy
from sb3_conther.torch_layers import ContextTransformerExtractor, TransformerSettings, TrXLIEncoder
from sb3_conther.version import __version__
from sb3_conther.wrappers import ContextWindowWrapper

# "ContextTransformerPolicy" and "ContextMlpPolicy" for TD3, DDPG, SAC and TQC as soon as the package is imported.
register_policy_aliases()
register_mlp_policy_aliases()

__all__ = [
    "CONTHER",
    "ContextHerReplayBuffer",
    "ContextTransformerExtractor",
    "ContextWindowWrapper",
    "EpochEvalCallback",
    "GoalStrategy",
    "MlpSACPolicy",
    "MlpTD3Policy",
    "MlpTQCPolicy",
    "TrXLIEncoder",
    "TransformerSACPolicy",
    "TransformerSettings",
    "TransformerTD3Policy",
    "TransformerTQCPolicy",
    "__version__",
    "register_mlp_policy_aliases",
    "register_policy_aliases",
]
