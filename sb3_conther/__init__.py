"""sb3_conther: CONTHER (TD3 + HER + a Transformer over the last K+1 steps) for Stable-Baselines3."""

from sb3_conther import legacy
from sb3_conther.conther import CONTHER
from sb3_conther.core.buffers import ContextHerReplayBuffer, GoalStrategy
from sb3_conther.core.layers import ContextTransformerExtractor, TransformerSettings, TrXLIEncoder
from sb3_conther.core.mlp_policies import MlpSACPolicy, MlpTD3Policy, MlpTQCPolicy, register_mlp_policy_aliases
from sb3_conther.core.policies import TransformerSACPolicy, TransformerTD3Policy, TransformerTQCPolicy, register_policy_aliases
from sb3_conther.core.wrappers import ContextWindowWrapper
from sb3_conther.protocol.callbacks import EpochEvalCallback
from sb3_conther.version import __version__

# "ContextTransformerPolicy" and "ContextMlpPolicy" for TD3, DDPG, SAC and TQC as soon as the package is imported.
register_policy_aliases()
register_mlp_policy_aliases()
# Names that zips and checkpoints of 0.3.0 and older pickled (sb3_conther.policies, ...) still import.
legacy.alias_moved_modules()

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
