"""UR3Reach-v0: bring the Hand-E's tool centre point to a random point around the UR3."""

from __future__ import annotations

from typing import Any

import numpy as np

from conther_envs.ur3_env import MujocoUR3Env


class UR3ReachEnv(MujocoUR3Env):
    """
    ## Description

    The point-reaching task of CONTHER (paper, section IV-A/B): a UR3 arm with a Robotiq Hand-E
    gripper stands on a table and must bring the point between the gripper's fingertips (the TCP,
    0.146 m from the tool flange) to within ``distance_threshold`` of a target. Targets are drawn
    uniformly from a torus around the base raised above the table: horizontal radius
    0.20-0.40 m from the base axis and height 0.05-0.35 m above the table top, all the way round.
    Every such point is within 0.45 m of the shoulder, inside the UR3's 0.5 m reach.

    ## Action Space

    ``Box(-1, 1, (6,), float32)``: one joint-velocity command per joint, as a share of that joint's
    speed in ``action_scale``. Actions outside [-1, 1] are clipped; a wrong shape or NaN raises a
    ValueError.

    Joint dynamics as on the real arm driven by ``speedj(qd, a, t)``: the commanded speeds are
    approached at ``max_joint_acceleration`` (default 5.0 rad/s^2 on the leading joint, the value
    Universal Robots' ROS 2 driver gives MoveIt for UR arms, which have no acceleration limit of their
    own), so an action of 1 from rest takes 12 steps to reach full speed and a reversal 24; the
    observation holds no velocities, so only the window shows how the arm moves. ``action_delay``
    (env steps, default 0) applies each action that many steps later. ``max_joint_acceleration=None``
    is the ideal servo of sb3_conther 0.1.0 (98 % of a commanded speed within one step).

    | Num | Joint         | Speed at action 1 | Share of the UR3 limit |
    |-----|---------------|-------------------|------------------------|
    | 0   | shoulder_pan  | 135 deg/s         | 0.75 of 180 deg/s      |
    | 1   | shoulder_lift | 135 deg/s         | 0.75 of 180 deg/s      |
    | 2   | elbow         | 135 deg/s         | 0.75 of 180 deg/s      |
    | 3   | wrist_1       | 135 deg/s         | 0.375 of 360 deg/s     |
    | 4   | wrist_2       | 135 deg/s         | 0.375 of 360 deg/s     |
    | 5   | wrist_3       | 90 deg/s          | 0.25 of 360 deg/s      |

    ## Observation Space

    A Dict. ``observation`` (63 floats; 69 with ``include_velocities=True``): the robot's own state only.
    The goal is not copied into it (GoalEnv convention, as in gymnasium_robotics' Fetch tasks):
    HER relabels ``desired_goal``, and a copy would keep the old target in relabelled samples.

    | Index   | Content                                                                                  | Frame |
    |---------|------------------------------------------------------------------------------------------|-------|
    | 0-17    | positions (x, y, z) of the links shoulder, upper_arm, forearm, wrist_1, wrist_2, wrist_3 | world |
    | 18-53   | orientation of the same links, rotation 6D (first two columns of the rotation matrix)    | world |
    | 54-59   | joint angles (rad, raw)                                                                  | -     |
    | 60-62   | TCP position                                                                             | robot |
    | 63-68   | joint velocities (rad/s), only with ``include_velocities=True``                          | -     |

    Under ``sb3_conther.ContextWindowWrapper(env, K, past_actions=True)`` every step of the window
    also ends with the action taken before it (6 more floats, zeros at reset), and so does each token.

    ``achieved_goal``: the TCP position (3, robot frame). ``desired_goal``: the target (3, robot frame).
    The robot frame is the ``base`` body (on the table top, z up); the world frame has its origin on
    the floor under the base (the table top is at z = 0.75 m).

    ## Rewards

    Sparse: 0 if ``||achieved_goal - desired_goal|| <= distance_threshold`` else -1.
    ``compute_reward`` takes batches (norm over the last axis), as HER needs.

    ## Starting State

    Home pose (0, -pi/2, pi/2, -pi/2, -pi/2, 0) rad plus uniform noise of +-``initial_qpos_noise``
    on each joint, at rest; a new target.

    ## Episode End

    No termination. Truncation after 50 steps (``max_episode_steps`` of the registration): 2 s at
    25 Hz (20 physics steps of 0.002 s per env step). 50 steps are what FetchReach uses and short
    enough for the paper's protocol (25 epochs of 50 episodes) on two CPU cores; at 25 Hz a context
    window of K + 1 = 7 steps spans 0.28 s of motion.

    ## Arguments

    ``gymnasium.make("UR3Reach-v0", distance_threshold=0.1, initial_qpos_noise=0.05,
    include_velocities=False, max_joint_acceleration=5.0, action_delay=0, n_substeps=20,
    render_mode=None, width=480, height=480, camera_name="overview")``. See
    :class:`conther_envs.ur3_env.MujocoUR3Env`.

    ## Version History

    * v0 (sb3_conther 0.2.0): the observation no longer copies the target (63 floats, was 66);
      joint speeds ramp at ``max_joint_acceleration`` (5.0 rad/s^2; None was 0.1.0's servo); ``action_delay``.
      Models trained on 0.1.0 observations do not load against it (``CONTHER.load`` says why).
    * v0 (sb3_conther 0.1.0): first version (MuJoCo port of the paper's Unity scene).
    """

    #: Horizontal radius (m) of the goal torus, measured from the base axis.
    goal_radius_range = (0.20, 0.40)
    #: Height band (m) of the goal torus above the table top (the robot frame's z = 0).
    goal_height_range = (0.05, 0.35)

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(model_file="ur3_reach.xml", **kwargs)

    def _sample_goal(self) -> np.ndarray:
        return self.sample_torus_points(1)[0]

    def sample_torus_points(self, n: int) -> np.ndarray:
        """``n`` points (n, 3) uniform in the volume of the goal torus, robot frame, from ``np_random``."""
        r_min, r_max = self.goal_radius_range
        z_min, z_max = self.goal_height_range
        # sqrt of a uniform r^2 makes the density uniform over the annulus area, not crowded at r_min.
        radius = np.sqrt(self.np_random.uniform(r_min**2, r_max**2, size=n))
        angle = self.np_random.uniform(-np.pi, np.pi, size=n)
        height = self.np_random.uniform(z_min, z_max, size=n)
        return np.stack([radius * np.cos(angle), radius * np.sin(angle), height], axis=-1)
