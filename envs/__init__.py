"""MuJoCo UR3 environments for sb3_conther, installed under the import name ``conther_envs``.

Importing the package registers the task ids with gymnasium::

    import gymnasium as gym
    import conther_envs  # noqa: F401

    env = gym.make("UR3Reach-v0")
"""

from __future__ import annotations

import contextlib
import io
import sys

from gymnasium.envs.registration import register, registry

# gymnasium-robotics (1.2.1-1.4.2) prints a notice to stderr when imported, about the rewards of its
# Adroit hand tasks, which this package does not use: import it once here with that line held back
# and anything else it prints passed on.
with contextlib.redirect_stderr(io.StringIO()) as _printed:
    import gymnasium_robotics  # noqa: F401
_other = [line for line in _printed.getvalue().splitlines() if not line.startswith("AdroitHandRelocateDense-v1")]
if _other:
    print("\n".join(_other), file=sys.stderr)

from conther_envs.reach import UR3ReachEnv  # noqa: E402
from conther_envs.trajectory import UR3CircleEnv, UR3SinusoidEnv, UR3SpiralEnv, UR3TrajectoryEnv  # noqa: E402
from conther_envs.ur3_env import HOME_QPOS, JOINT_NAMES, LINK_NAMES, SPEED_LIMITS, UR3_JOINT_ACCELERATION, MujocoUR3Env  # noqa: E402

#: (id, entry point, episode length in env steps). The trajectory tasks with obstacles join this list.
TASKS: tuple[tuple[str, str, int], ...] = (
    ("UR3Reach-v0", "conther_envs.reach:UR3ReachEnv", 50),
    ("UR3Sinusoid-v0", "conther_envs.trajectory:UR3SinusoidEnv", 50),
    ("UR3Circle-v0", "conther_envs.trajectory:UR3CircleEnv", 100),
    ("UR3Spiral-v0", "conther_envs.trajectory:UR3SpiralEnv", 100),
)

for _env_id, _entry_point, _max_episode_steps in TASKS:
    # Re-importing (e.g. under pytest's module reloading) must not re-register.
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point, max_episode_steps=_max_episode_steps)

__all__ = [
    "HOME_QPOS",
    "JOINT_NAMES",
    "LINK_NAMES",
    "SPEED_LIMITS",
    "TASKS",
    "UR3_JOINT_ACCELERATION",
    "MujocoUR3Env",
    "UR3CircleEnv",
    "UR3ReachEnv",
    "UR3SinusoidEnv",
    "UR3SpiralEnv",
    "UR3TrajectoryEnv",
]
