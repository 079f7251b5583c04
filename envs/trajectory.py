"""UR3Sinusoid-v0, UR3Circle-v0, UR3Spiral-v0: follow a moving target past three moving obstacles."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from conther_envs.ur3_env import MujocoUR3Env


def translate_with_target(desired_goal: Any, new_target: Any) -> np.ndarray:
    """
    Move a compound goal [target, obstacle_1, ..., obstacle_n] so that its target is ``new_target``.

    Every point of the goal moves by ``new_target - target``; over a window that displacement is
    taken step by step, so each step keeps its own offsets between the obstacles and the target.

    :param desired_goal: (..., (1 + n) * d) goals, target first; (batch, d') or windows (batch, L, d').
    :param new_target: (batch, d) points; one per goal, or one per window (broadcast over its steps).
    :return: Goals shaped like ``desired_goal``, of its dtype.
    """
    goal, target = np.asarray(desired_goal), np.asarray(new_target)
    dim = target.shape[-1]
    if goal.shape[-1] % dim != 0:
        raise ValueError(f"relabel_goal needs a desired goal made of {dim}-D points, got {goal.shape[-1]} values.")
    if goal.ndim == target.ndim + 1:  # windows: one new target for every step
        target = target[..., None, :]
    points = goal.reshape(*goal.shape[:-1], -1, dim)
    shift = target - points[..., 0, :]
    return (points + shift[..., None, :]).reshape(goal.shape).astype(goal.dtype, copy=False)


class UR3TrajectoryEnv(MujocoUR3Env):
    """
    Common base of the trajectory-following tasks with obstacles (CONTHER, section IV-C).

    The target moves along a path (defined by the subclass as a function of the episode step,
    ``_target_path``) and three obstacles move around it (``_obstacle_path``). Both are sampled
    afresh at every reset (``_sample_path``) and shown to the agent in steps: the positions of
    step ``n`` are those of the path at step ``update_every * (n // update_every)``, so they
    hold for ``update_every`` steps and then jump. The paper ties the period to the context,
    K/2 (3 for K = 6), so that a window sees at least two positions; the YAML files set it so.

    Obstacles are placed above the target, each at a random horizontal offset of
    ``obstacle_threshold + obstacle_spread`` (m) from it and a random height
    ``obstacle_height_range`` (m) above it, spread round it at about 120 degrees from each other,
    and every obstacle circles its own vertical axis (radius ``rotation_radius``, period
    ``rotation_period`` steps, one random direction per episode). Whatever the vertical motion,
    an obstacle therefore stays at least ``obstacle_threshold + 0.015`` m from the target
    horizontally, so the target itself is always a success. Obstacles are markers for the
    reward, not colliders: the arm passes through them.

    :param update_every: Steps for which the target and obstacles hold their positions (>= 1; the
        paper: K/2 for a context of K steps).
    :param distance_threshold: Success radius (m) around the target (the paper: 0.09).
    :param obstacle_threshold: Distance (m) the TCP must keep from every obstacle (the paper: 0.05).
    :param kwargs: See :class:`conther_envs.ur3_env.MujocoUR3Env` (``n_substeps``, ``initial_qpos_noise``,
        ``include_velocities``, rendering).
    """

    #: The paper halves the action amplitude of the reach task for the obstacle tasks.
    action_amplitude: ClassVar[float] = 0.5
    n_obstacles: ClassVar[int] = 3
    #: Horizontal distance (m) of an obstacle's axis from the target, beyond ``obstacle_threshold``.
    obstacle_spread: ClassVar[tuple[float, float]] = (0.03, 0.06)
    #: Height (m) of an obstacle above the target at the start of the episode.
    obstacle_height_range: ClassVar[tuple[float, float]] = (0.04, 0.10)
    #: Radius (m) and period (steps) of each obstacle's circle about its own vertical axis.
    rotation_radius: ClassVar[float] = 0.015
    rotation_period: ClassVar[float] = 24.0
    #: Goal region of the reach task (robot frame): horizontal radius from the base axis, height above the table.
    goal_radius_range: ClassVar[tuple[float, float]] = (0.20, 0.40)
    goal_height_range: ClassVar[tuple[float, float]] = (0.05, 0.35)

    def __init__(
        self,
        update_every: int = 3,
        distance_threshold: float = 0.09,
        obstacle_threshold: float = 0.05,
        **kwargs: Any,
    ) -> None:
        if isinstance(update_every, bool) or not isinstance(update_every, (int, np.integer)) or update_every < 1:
            raise ValueError(
                f"update_every must be an int >= 1 (steps positions hold; the paper uses K/2 = 3), got {update_every!r}."
            )
        if not obstacle_threshold > 0:
            raise ValueError(
                f"obstacle_threshold must be a positive distance in metres (the paper uses 0.05), got {obstacle_threshold!r}."
            )
        self.update_every = int(update_every)
        self.obstacle_threshold = float(obstacle_threshold)
        #: Steps taken since the last reset.
        self.elapsed_steps = 0
        #: This episode's path parameters (documented per task), sampled at reset.
        self.path: dict[str, Any] = {}
        super().__init__(model_file="ur3_trajectory.xml", distance_threshold=distance_threshold, **kwargs)
        model = self.model
        names = [f"obstacle_{i + 1}" for i in range(self.n_obstacles)]
        self._obstacle_mocaps = np.array([int(model.body_mocapid[model.body(name).id]) for name in names])
        for name in names:  # the translucent sphere shows the keep-out radius
            model.geom(f"{name}_zone").size[0] = self.obstacle_threshold

    # ------------------------------------------------------------------ goals
    def goals_at(self, steps: Any) -> np.ndarray:
        """Desired goals (n, 12) = [target, obstacle_1, obstacle_2, obstacle_3] on the path at ``steps`` (not held)."""
        t = np.atleast_1d(np.asarray(steps, dtype=np.float64))
        target = self._target_path(t)
        rotation = (
            self.path["rotation_direction"] * 2 * np.pi * t[:, None] / self.rotation_period + self.path["rotation_phase"]
        )
        circling = self.rotation_radius * np.stack([np.cos(rotation), np.sin(rotation), np.zeros_like(rotation)], axis=-1)
        obstacles = self._obstacle_path(t, target) + circling
        return np.concatenate([target[:, None], obstacles], axis=1).reshape(len(t), -1)

    def held_step(self, step: int) -> int:
        """The path step whose positions are shown at episode step ``step``."""
        return step - step % self.update_every

    def _sample_goal(self) -> np.ndarray:
        self.elapsed_steps = 0
        rng = self.np_random
        n = self.n_obstacles
        spread = self.obstacle_threshold + rng.uniform(*self.obstacle_spread, size=n)
        angle = rng.uniform(-np.pi, np.pi) + 2 * np.pi * np.arange(n) / n + rng.uniform(-0.3, 0.3, size=n)
        height = rng.uniform(*self.obstacle_height_range, size=n)
        self.path = {
            "obstacle_offsets": np.stack([spread * np.cos(angle), spread * np.sin(angle), height], axis=-1),
            "rotation_phase": rng.uniform(-np.pi, np.pi, size=n),
            "rotation_direction": float(rng.choice([-1.0, 1.0])),
        }
        self.path.update(self._sample_path())
        return self.goals_at(0)[0]

    def _step_callback(self) -> None:
        self.elapsed_steps += 1
        if self.elapsed_steps % self.update_every == 0:
            self.goal = self.goals_at(self.elapsed_steps)[0]

    def _sample_path(self) -> dict[str, Any]:
        """This episode's path parameters, from ``np_random``."""
        raise NotImplementedError

    def _target_path(self, t: np.ndarray) -> np.ndarray:
        """Target positions (n, 3), robot frame, at (possibly fractional) steps ``t`` (n,)."""
        raise NotImplementedError

    def _obstacle_path(self, t: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Obstacle axes (n, 3, 3) at steps ``t`` given the target there; the base class adds the circling."""
        return target[:, None] + self.path["obstacle_offsets"]

    # ---------------------------------------------------------------- rewards
    def split_goal(self, desired_goal: Any) -> tuple[np.ndarray, np.ndarray]:
        """(target (..., 3), obstacles (..., 3, 3)) of a (batch of) desired goal(s)."""
        goal = np.asarray(desired_goal)
        return goal[..., :3], goal[..., 3:].reshape(*goal.shape[:-1], self.n_obstacles, 3)

    def _success_terms(self, achieved_goal: Any, desired_goal: Any) -> tuple[np.ndarray, np.ndarray]:
        achieved = np.asarray(achieved_goal)
        target, obstacles = self.split_goal(desired_goal)
        reached = np.linalg.norm(achieved - target, axis=-1) <= self.distance_threshold
        clear = np.all(np.linalg.norm(achieved[..., None, :] - obstacles, axis=-1) >= self.obstacle_threshold, axis=-1)
        return reached, clear

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """0.5 * (r_goal + r_obst), each 0 or -1 (batched over leading axes)."""
        reached, clear = self._success_terms(achieved_goal, desired_goal)
        return (0.5 * (reached.astype(np.float32) + clear.astype(np.float32)) - 1.0).astype(np.float32)

    def _is_success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> float:
        reached, clear = self._success_terms(achieved_goal, desired_goal)
        return float(reached & clear)

    def relabel_goal(self, desired_goal: Any, achieved_goal: Any) -> np.ndarray:
        """
        HER relabelling of compound goals (CONTHER, section IV-C), step by step over a window.

        The target becomes ``achieved_goal`` and every obstacle is translated by the displacement of
        the target, so it keeps the offset to the new target that it had to the old one. Over a
        window the rule applies per step: in step ``i`` the target becomes the new target (the same
        in every step) and the obstacles move by ``new_target - target_i``, so their motion inside
        the window survives relabelling.

        :param desired_goal: Goals (..., 12) = [target, obstacle_1, obstacle_2, obstacle_3]: a batch
            (batch, 12), or windows (batch, K+1, 12).
        :param achieved_goal: New targets, one per goal or per window: (batch, 3).
        :return: Relabelled goals, shaped like ``desired_goal``.
        """
        return translate_with_target(desired_goal, achieved_goal)

    def _render_callback(self) -> None:
        target, obstacles = self.split_goal(self.goal)
        self.data.mocap_pos[self._target_mocap] = self.robot_to_world(target)
        self.data.mocap_pos[self._obstacle_mocaps] = self.robot_to_world(obstacles)

    @staticmethod
    def _on_arc(radius: Any, angle: Any, height: Any) -> np.ndarray:
        """Points (n, 3) at horizontal ``radius`` from the base axis, azimuth ``angle`` and ``height``."""
        return np.stack(np.broadcast_arrays(radius * np.cos(angle), radius * np.sin(angle), height), axis=-1)


_CARD_COMMON = """
    ## Action Space

    ``Box(-1, 1, (6,), float32)``: joint-velocity commands as for UR3Reach-v0, with the amplitude
    halved (paper, section IV-C): 67.5 deg/s at action 1 on shoulder_pan, shoulder_lift, elbow,
    wrist_1 and wrist_2, 45 deg/s on wrist_3. The same real-arm joint dynamics as UR3Reach-v0:
    commanded speeds ramp at ``max_joint_acceleration`` (5.0 rad/s^2 by default, None for an ideal
    servo), and ``action_delay`` steps pass between choosing an action and applying it.

    ## Observation Space

    A Dict. ``observation`` (63 floats; 69 with ``include_velocities=True``): the robot's own
    state, as for UR3Reach-v0. Neither the target nor the obstacles are copied into it: they are
    in ``desired_goal`` only, which HER relabels (a copy would keep the old goal in relabelled samples).
    Under ``sb3_conther.ContextWindowWrapper(env, K, past_actions=True)`` every step of the window
    also ends with the action taken before it (6 more floats, zeros at reset), and so does each token.

    | Index   | Content                                                                                  | Frame |
    |---------|------------------------------------------------------------------------------------------|-------|
    | 0-17    | positions (x, y, z) of the links shoulder, upper_arm, forearm, wrist_1, wrist_2, wrist_3 | world |
    | 18-53   | orientation of the same links, rotation 6D (first two columns of the rotation matrix)    | world |
    | 54-59   | joint angles (rad, raw)                                                                  | -     |
    | 60-62   | TCP position                                                                             | robot |
    | 63-68   | joint velocities (rad/s), only with ``include_velocities=True``                          | -     |

    ``achieved_goal``: the TCP position (3, robot frame). ``desired_goal`` (12, robot frame):
    [target, obstacle_1, obstacle_2, obstacle_3], as shown at this step (held for
    ``update_every`` steps). ``relabel_goal(desired_goal, achieved_goal)`` is the HER rule
    ContextHerReplayBuffer picks up: the target moves to the achieved goal and the obstacles by
    the same displacement, step by step over a window (``conther_envs.trajectory.translate_with_target``).

    ## Rewards

    ``0.5 * (r_goal + r_obst)``: ``r_goal`` is 0 if the TCP is within ``distance_threshold``
    (0.09 m) of the target, else -1; ``r_obst`` is 0 if every obstacle is at least
    ``obstacle_threshold`` (0.05 m) from the TCP, else -1. So -1, -0.5 or 0; ``info["is_success"]``
    is 1.0 when both terms are 0. ``compute_reward`` takes batches (leading axes), as HER needs.

    ## Starting State

    Home pose (0, -pi/2, pi/2, -pi/2, -pi/2, 0) rad plus uniform noise of +-``initial_qpos_noise``,
    at rest, as for UR3Reach-v0; a new path with random horizontal start, and new obstacles.
    Every target point lies in the goal region of UR3Reach-v0 (0.20-0.40 m from the base axis,
    0.05-0.35 m above the table), so the whole path is reachable.
"""

_CARD_ARGUMENTS = """
    ## Arguments

    ``gymnasium.make("{env_id}", update_every=3, distance_threshold=0.09, obstacle_threshold=0.05,
    initial_qpos_noise=0.05, include_velocities=False, max_joint_acceleration=5.0, action_delay=0,
    n_substeps=20, render_mode=None, width=480, height=480, camera_name="overview")``. See :class:`UR3TrajectoryEnv` and
    :class:`conther_envs.ur3_env.MujocoUR3Env`.

    ## Version History

    * v0 (sb3_conther 0.2.0): the observation no longer copies the target and obstacles (63 floats,
      was 75); ``update_interval`` is now ``update_every``; relabelling keeps each window step's offsets;
      joint speeds ramp at ``max_joint_acceleration`` (5.0 rad/s^2; None was 0.1.0's servo); ``action_delay``.
    * v0 (sb3_conther 0.1.0): first version.
"""


class UR3SinusoidEnv(UR3TrajectoryEnv):
    __doc__ = (
        """
    ## Description

    Follow a vertical sinusoid past three moving obstacles (CONTHER, section IV-C, figure 3b). The
    target travels along an arc round the base (radius 0.25-0.35 m, random start azimuth and
    direction, 0.005 m per step) while its height oscillates: ``z = z_c + A sin(2 pi t / 50 + phi)``,
    one period per 50-step episode, with a new amplitude ``A`` in 0.03-0.09 m every episode, a
    random phase ``phi`` and a random centre ``z_c`` in [0.05 + A, 0.35 - A] m. The obstacles
    start above the target, follow it horizontally, move vertically opposite to it (half its
    displacement: ``z_obst = z_obst(0) - 0.5 (z(t) - z(0))``) and circle their own axes.
    ``path`` holds ``radius``, ``start_angle``, ``direction``, ``amplitude``, ``centre_height``, ``phase``.
"""
        + _CARD_COMMON
        + """
    ## Episode End

    No termination. Truncation after 50 steps (2 s at 25 Hz, as UR3Reach-v0): one period of the sinusoid.
"""
        + _CARD_ARGUMENTS.format(env_id="UR3Sinusoid-v0")
    )

    arc_radius_range: ClassVar[tuple[float, float]] = (0.25, 0.35)
    #: Arc length (m) the target travels round the base per step.
    arc_speed: ClassVar[float] = 0.005
    amplitude_range: ClassVar[tuple[float, float]] = (0.03, 0.09)
    #: Period of the vertical oscillation, in steps.
    period: ClassVar[float] = 50.0
    #: Share of the target's vertical displacement the obstacles make, the other way.
    opposite_ratio: ClassVar[float] = 0.5

    def _sample_path(self) -> dict[str, Any]:
        rng = self.np_random
        amplitude = rng.uniform(*self.amplitude_range)
        z_min, z_max = self.goal_height_range
        return {
            "radius": rng.uniform(*self.arc_radius_range),
            "start_angle": rng.uniform(-np.pi, np.pi),
            "direction": float(rng.choice([-1.0, 1.0])),
            "amplitude": amplitude,
            "centre_height": rng.uniform(z_min + amplitude, z_max - amplitude),
            "phase": rng.uniform(-np.pi, np.pi),
        }

    def _target_path(self, t: np.ndarray) -> np.ndarray:
        p = self.path
        angle = p["start_angle"] + p["direction"] * self.arc_speed * t / p["radius"]
        height = p["centre_height"] + p["amplitude"] * np.sin(2 * np.pi * t / self.period + p["phase"])
        return self._on_arc(p["radius"], angle, height)

    def _obstacle_path(self, t: np.ndarray, target: np.ndarray) -> np.ndarray:
        start_height = self._target_path(np.zeros(1))[0, 2]
        axes = super()._obstacle_path(t, target)
        # Opposite to the target: from its start height, minus the obstacle's own share of the target's rise.
        axes[..., 2] -= (1.0 + self.opposite_ratio) * (target[:, None, 2] - start_height)
        return axes


class UR3CircleEnv(UR3TrajectoryEnv):
    __doc__ = (
        """
    ## Description

    Follow a horizontal circle whose radius changes after each full cycle, past three moving
    obstacles (CONTHER, section IV-C, figure 3c). The circle's centre is at a random azimuth,
    0.28-0.32 m from the base axis and 0.08-0.30 m above the table; the target goes round it once
    every 48 steps (random start angle and direction). At the end of every cycle the radius
    changes to a new value in 0.03-0.08 m, at least 0.01 m from the last one (the target then
    jumps radially to the new circle). The obstacles repeat the target's motion (a fixed offset
    above it) and circle their own axes.
    ``path`` holds ``centre`` (3,), ``start_angle``, ``direction`` and ``radii`` (radius of
    cycle k: ``radii[k % 16]``).
"""
        + _CARD_COMMON
        + """
    ## Episode End

    No termination. Truncation after 100 steps (4 s at 25 Hz): two full cycles of 48 steps, so
    the radius changes twice per episode. 50 steps would leave one cycle, or a cycle too fast to
    follow at the halved action amplitude.
"""
        + _CARD_ARGUMENTS.format(env_id="UR3Circle-v0")
    )

    circle_radius_range: ClassVar[tuple[float, float]] = (0.03, 0.08)
    centre_radius_range: ClassVar[tuple[float, float]] = (0.28, 0.32)
    height_range: ClassVar[tuple[float, float]] = (0.08, 0.30)
    #: Steps per full cycle.
    period: ClassVar[float] = 48.0
    #: Least change (m) of the radius from one cycle to the next.
    min_radius_change: ClassVar[float] = 0.01
    n_radii: ClassVar[int] = 16

    def _sample_path(self) -> dict[str, Any]:
        rng = self.np_random
        low, high = self.circle_radius_range
        span = high - low
        radii = [rng.uniform(low, high)]
        for _ in range(self.n_radii - 1):
            # A step of at least min_radius_change, wrapped round the range: never the same radius twice in a row.
            step = rng.uniform(self.min_radius_change, span - self.min_radius_change)
            radii.append(low + (radii[-1] - low + step) % span)
        azimuth = rng.uniform(-np.pi, np.pi)
        return {
            "centre": self._on_arc(rng.uniform(*self.centre_radius_range), azimuth, rng.uniform(*self.height_range)),
            "start_angle": rng.uniform(-np.pi, np.pi),
            "direction": float(rng.choice([-1.0, 1.0])),
            "radii": np.array(radii),
        }

    def _target_path(self, t: np.ndarray) -> np.ndarray:
        p = self.path
        radius = p["radii"][(t // self.period).astype(int) % self.n_radii]
        angle = p["start_angle"] + p["direction"] * 2 * np.pi * t / self.period
        return p["centre"] + self._on_arc(radius, angle, 0.0)


class UR3SpiralEnv(UR3TrajectoryEnv):
    __doc__ = (
        """
    ## Description

    Follow a spiral forward and back, past three moving obstacles (CONTHER, section IV-C,
    figure 3d). The spiral's axis is an arc round the base (radius 0.27-0.33 m, height
    0.12-0.28 m, random start azimuth and direction) 0.2 m long; the target winds round it in the
    vertical plane through the base axis, 1.5 turns per traversal. A traversal takes 50 steps:
    forward along the axis, then back, and so on. The amplitude (the distance from the axis) grows
    linearly from 0.02 m to 0.07 m during every traversal, forward or back, and drops back to
    0.02 m when the next traversal starts. The obstacles move with the target, oscillate
    vertically (0.02 m, period 20 steps, own phases) and circle their own axes.
    ``path`` holds ``radius``, ``height``, ``start_angle``, ``direction``, ``spin_phase`` and
    ``oscillation_phase`` (3,).
"""
        + _CARD_COMMON
        + """
    ## Episode End

    No termination. Truncation after 100 steps (4 s at 25 Hz): one traversal forward and one back.
"""
        + _CARD_ARGUMENTS.format(env_id="UR3Spiral-v0")
    )

    axis_radius_range: ClassVar[tuple[float, float]] = (0.27, 0.33)
    axis_height_range: ClassVar[tuple[float, float]] = (0.12, 0.28)
    #: Arc length (m) of the axis.
    axis_length: ClassVar[float] = 0.2
    amplitude_range: ClassVar[tuple[float, float]] = (0.02, 0.07)
    #: Steps per traversal of the axis, and turns round it per traversal.
    traversal_steps: ClassVar[float] = 50.0
    turns_per_traversal: ClassVar[float] = 1.5
    oscillation_amplitude: ClassVar[float] = 0.02
    oscillation_period: ClassVar[float] = 20.0

    def _sample_path(self) -> dict[str, Any]:
        rng = self.np_random
        return {
            "radius": rng.uniform(*self.axis_radius_range),
            "height": rng.uniform(*self.axis_height_range),
            "start_angle": rng.uniform(-np.pi, np.pi),
            "direction": float(rng.choice([-1.0, 1.0])),
            "spin_phase": rng.uniform(-np.pi, np.pi),
            "oscillation_phase": rng.uniform(-np.pi, np.pi, size=self.n_obstacles),
        }

    def traversal(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(traversal index, share of the traversal done in [0, 1)) at steps ``t``."""
        index = np.floor(t / self.traversal_steps)
        return index.astype(int), t / self.traversal_steps - index

    def _target_path(self, t: np.ndarray) -> np.ndarray:
        p = self.path
        index, done = self.traversal(t)
        progress = np.where(index % 2 == 0, done, 1.0 - done)  # forward, then back along the axis
        low, high = self.amplitude_range
        amplitude = low + (high - low) * done
        spin = p["spin_phase"] + 2 * np.pi * self.turns_per_traversal * t / self.traversal_steps
        angle = p["start_angle"] + p["direction"] * self.axis_length * progress / p["radius"]
        return self._on_arc(p["radius"] + amplitude * np.cos(spin), angle, p["height"] + amplitude * np.sin(spin))

    def _obstacle_path(self, t: np.ndarray, target: np.ndarray) -> np.ndarray:
        axes = super()._obstacle_path(t, target)
        phase = 2 * np.pi * t[:, None] / self.oscillation_period + self.path["oscillation_phase"]
        axes[..., 2] += self.oscillation_amplitude * np.sin(phase)
        return axes
