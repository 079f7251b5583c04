"""Base class of the UR3 + Hand-E goal environments (MuJoCo), in the style of gymnasium_robotics' ``robot_env``."""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import threading
from importlib import resources
from typing import Any, ClassVar, SupportsFloat

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium_robotics.core import GoalEnv

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
#: Bodies whose world pose goes into the observation: the six moving links. The base is fixed
#: and the Hand-E is rigid with wrist_3, so neither adds information.
LINK_NAMES = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
#: UR3 (CB3) joint speed limits, rad/s: 180 deg/s for the base, shoulder and elbow, 360 deg/s for the wrists.
SPEED_LIMITS = np.deg2rad([180.0, 180.0, 180.0, 360.0, 360.0, 360.0])
#: Home pose (rad): upper arm up, forearm level and pointing along +x of the base, gripper pointing down.
#: The TCP is then at (0.299, 0.112, 0.168) m in the robot frame, inside the goal region of the reach task.
HOME_QPOS = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
#: Default bound (rad/s^2) on how fast a joint's commanded speed may change, as ``speedj(qd, a, t)``
#: ramps it. The UR3 has no joint acceleration limit of its own (only torque limits); Universal
#: Robots' ROS 2 driver gives MoveIt 5.0 rad/s^2 for every joint as the value "chosen conservatively
#: to work in most use cases" (UniversalRobots/Universal_Robots_ROS2_Driver,
#: ur_moveit_config/config/joint_limits.yaml). At 5 rad/s^2 the full 135 deg/s of an action of 1 is
#: reached in 0.47 s (12 env steps) and a reversal takes twice that: the last step shows where the
#: arm is, the last K steps how it moves.
UR3_JOINT_ACCELERATION = 5.0
#: Columns 0 and 1 of a row-major flattened 3x3 rotation matrix: the continuous "rotation 6D" of
#: Zhou et al. (2019). Quaternions would jump between q and -q.
_ROT6D_COLUMNS = np.array([0, 3, 6, 1, 4, 7])


_OFFSCREEN_ADVICE = (
    "Render offscreen instead: gym.make(..., render_mode='rgb_array') with MUJOCO_GL=egl (or osmesa) returns "
    "frames as arrays (videos: rl_zoo3's record_video); or run under a virtual display, e.g. xvfb-run."
)
#: Opens GLFW (the library of MuJoCo's viewer) in a separate process: where the display is unreachable,
#: the viewer's own attempt can end the Python process from C.
_GLFW_PROBE = (
    "import sys, glfw\nglfw.ERROR_REPORTING = False\n"
    "def fail(what):\n    sys.exit((glfw.get_error()[1] or b'').decode(errors='replace') or what)\n"
    "glfw.init() or fail('glfw.init() failed')\n"
    "glfw.window_hint(glfw.VISIBLE, 0)\n"  # an OpenGL window too: a display without GLX passes init alone
    "glfw.create_window(1, 1, 'probe', None, None) or fail('no OpenGL window could be created')"
)


def _check_display() -> None:
    """
    Raise a RuntimeError unless a window can be opened (render_mode="human").

    Without a display, or with one that cannot be opened, MuJoCo's viewer (GLFW) ends the Python
    process from inside C, with no exception to catch; asking first (no display variable set, or a
    GLFW start in a child process that fails) turns that into an error that says what to do.
    """
    if not sys.platform.startswith("linux"):
        return
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RuntimeError(
            "render_mode='human' opens a window, but this machine has no display (neither DISPLAY nor "
            f"WAYLAND_DISPLAY is set). {_OFFSCREEN_ADVICE}"
        )
    try:
        probe = subprocess.run([sys.executable, "-c", _GLFW_PROBE], capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:  # a remote display that does not answer
        probe = subprocess.CompletedProcess(_GLFW_PROBE, 1, "", "no answer from the display within 30 s")
    if probe.returncode != 0:
        said = probe.stderr.strip().splitlines()[-1:] or [f"exit code {probe.returncode}"]  # GLFW's own words
        display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        raise RuntimeError(
            f"render_mode='human' opens a window, but the display {display!r} cannot be opened ({said[0]}). "
            + _OFFSCREEN_ADVICE
        )


class MujocoUR3Env(GoalEnv):
    """
    A UR3 with a Robotiq Hand-E on a table, under joint-velocity control, as a goal env.

    Subclasses define the task through the template methods ``_sample_goal``, ``_is_success``,
    ``_step_callback`` (goals that move), ``_render_callback`` (markers) and, for goals that carry
    more than the target (obstacle tasks), ``_target_position`` and ``compute_reward``.

    Control: an action in [-1, 1]^6 is a joint-velocity command in units of ``action_scale``
    (rad/s per unit action), as UR's ``speedj(qd, a, t)``: the commanded speed is approached at no
    more than ``max_joint_acceleration`` (rad/s^2, the ``a`` of speedj, applied to the leading joint
    with the others scaled so that all arrive together: a straight line in joint-velocity space),
    ramped every physics step, and tracked by the model's ``<velocity>`` actuators; every body is
    gravity compensated, as the UR controller does. ``max_joint_acceleration=None`` is an ideal
    servo: the command is held for the whole env step (``n_substeps`` physics steps of 0.002 s) and
    reached within one. ``action_delay=d`` applies the action chosen d env steps earlier (as over a
    network link to the controller); the arm stands still for the first d steps of an episode.

    Frames: the robot frame is the frame of the ``base`` body (on the table top, z up, x along the
    arm at zero angles). It differs from the UR DH base frame by a yaw of pi about z.

    Episodes never terminate and the env never truncates by itself: the registered ids add a
    ``TimeLimit`` (``max_episode_steps``), as gymnasium_robotics does for Fetch.

    :param model_file: MJCF scene file name inside ``conther_envs/assets``.
    :param n_substeps: Physics steps per env step (the control period is ``n_substeps * 0.002`` s).
    :param distance_threshold: Success radius (m) around the target; must be positive.
    :param initial_qpos_noise: Half-width (rad) of the uniform noise added to every joint of the home pose at reset.
    :param include_velocities: Append the joint velocities (rad/s) to the observation (the paper's observation has none).
    :param max_joint_acceleration: Bound (rad/s^2) on the rate of change of the commanded joint speed
        (leading joint), > 0; ``None`` for the ideal servo of sb3_conther 0.1.0. The default, 5.0, is
        the value Universal Robots' ROS 2 driver gives MoveIt for the UR arms (``UR3_JOINT_ACCELERATION``).
    :param action_delay: Env steps (an int >= 0) between choosing an action and applying it.
    :param render_mode: None, "human" (passive MuJoCo viewer) or "rgb_array" (offscreen ``mujoco.Renderer``).
    :param width: Width (pixels) of ``rgb_array`` frames.
    :param height: Height (pixels) of ``rgb_array`` frames.
    :param camera_name: Camera used for ``rgb_array`` frames.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 25}

    #: Share of each joint's speed limit that a unit action commands (the paper's "pre-selected
    #: proportions"). 0.75 of 180 deg/s on the three big joints moves the TCP up to ~3 cm per step at
    #: 25 Hz, so a 2 s episode can swing the arm half way round the base; the wrists get 135 deg/s
    #: (wrist 1 and 2 tilt the 0.23 m long wrist-gripper lever) and wrist 3, which turns the gripper
    #: about the TCP and so hardly moves it, 90 deg/s.
    speed_proportions: ClassVar[np.ndarray] = np.array([0.75, 0.75, 0.75, 0.375, 0.375, 0.25])
    #: Multiplier on every proportion; the obstacle tasks halve the action amplitude (paper, section IV-C).
    action_amplitude: ClassVar[float] = 1.0

    def __init__(
        self,
        model_file: str = "ur3_reach.xml",
        n_substeps: int = 20,
        distance_threshold: float = 0.1,
        initial_qpos_noise: float = 0.05,
        include_velocities: bool = False,
        max_joint_acceleration: float | None = UR3_JOINT_ACCELERATION,
        action_delay: int = 0,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        camera_name: str = "overview",
    ) -> None:
        if not distance_threshold > 0:
            raise ValueError(
                f"distance_threshold must be a positive distance in metres (the paper uses 0.1), got {distance_threshold!r}."
            )
        if int(n_substeps) < 1:
            raise ValueError(f"n_substeps must be >= 1 physics steps per env step, got {n_substeps!r}.")
        if initial_qpos_noise < 0:
            raise ValueError(f"initial_qpos_noise must be >= 0 rad, got {initial_qpos_noise!r}.")
        if max_joint_acceleration is not None and (
            isinstance(max_joint_acceleration, bool)
            or not isinstance(max_joint_acceleration, (int, float, np.integer, np.floating))
            or not np.isfinite(max_joint_acceleration)
            or max_joint_acceleration <= 0
        ):
            raise ValueError(
                "max_joint_acceleration must be a positive, finite number of rad/s^2 (the real arm's default is "
                f"{UR3_JOINT_ACCELERATION}) or None for an ideal servo, got {max_joint_acceleration!r}."
            )
        if isinstance(action_delay, bool) or not isinstance(action_delay, (int, np.integer)) or action_delay < 0:
            raise ValueError(f"action_delay must be an int >= 0 (env steps), got {action_delay!r}.")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"Unknown render_mode {render_mode!r}; use None, 'human' (a window) or 'rgb_array' (offscreen frames)."
            )
        self.distance_threshold = float(distance_threshold)
        self.n_substeps = int(n_substeps)
        self.initial_qpos_noise = float(initial_qpos_noise)
        self.include_velocities = bool(include_velocities)
        self.max_joint_acceleration = None if max_joint_acceleration is None else float(max_joint_acceleration)
        self.action_delay = int(action_delay)
        #: Actions chosen but not applied yet, oldest first (part of the env's state: cleared at reset).
        self._pending_actions = np.zeros((self.action_delay, len(JOINT_NAMES)))
        #: The commanded joint speeds (rad/s) the ramp has reached, the ``ctrl`` of the velocity actuators.
        self._commanded_velocity = np.zeros(len(JOINT_NAMES))
        self.render_mode = render_mode
        self.width, self.height, self.camera_name = int(width), int(height), camera_name

        path = resources.files("conther_envs").joinpath("assets", model_file)
        with resources.as_file(path) as xml_path:
            self.model = mujoco.MjModel.from_xml_path(str(xml_path))
        self.data = mujoco.MjData(self.model)
        self.dt = self.model.opt.timestep * self.n_substeps
        # render_fps follows the control rate (gymnasium's checker compares them); per instance, as n_substeps is.
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}  # type: ignore[misc]

        # Ids and addresses are looked up once: the step then only does array indexing.
        model = self.model
        joint_ids = np.array([model.joint(name).id for name in JOINT_NAMES])
        self._qpos_adr = model.jnt_qposadr[joint_ids]
        self._qvel_adr = model.jnt_dofadr[joint_ids]
        self._actuator_ids = np.array([model.actuator(name).id for name in JOINT_NAMES])
        self._link_ids = np.array([model.body(name).id for name in LINK_NAMES])
        self._tcp_id = model.site("tcp").id
        self._flange_id = model.site("flange").id
        self._target_mocap = int(model.body_mocapid[model.body("target").id])
        self.joint_range = model.jnt_range[joint_ids].copy()
        self.action_scale = SPEED_LIMITS * self.speed_proportions * self.action_amplitude
        if np.any(self.action_scale > SPEED_LIMITS):
            raise ValueError(
                f"speed_proportions * action_amplitude must stay within the UR3 speed limits, got {self.action_scale}."
            )

        mujoco.mj_forward(self.model, self.data)
        # The base is welded to the world, so the robot frame is cached once.
        self.base_pos = self.data.xpos[model.body("base").id].copy()
        self.base_rot = self.data.xmat[model.body("base").id].reshape(3, 3).copy()

        self.action_space = spaces.Box(-1.0, 1.0, shape=(len(JOINT_NAMES),), dtype=np.float32)
        self.goal = self._sample_goal()
        obs = self._get_obs()
        self.observation_space = spaces.Dict(
            {key: spaces.Box(-np.inf, np.inf, shape=value.shape, dtype=np.float64) for key, value in obs.items()}
        )
        self._renderer: mujoco.Renderer | None = None
        self._viewer: Any = None
        self._viewer_threads: list[threading.Thread] = []

    # ----------------------------------------------------------------- frames
    def world_to_robot(self, points: np.ndarray) -> np.ndarray:
        """Points (..., 3) from the world frame to the robot (base) frame."""
        return (np.asarray(points) - self.base_pos) @ self.base_rot

    def robot_to_world(self, points: np.ndarray) -> np.ndarray:
        """Points (..., 3) from the robot (base) frame to the world frame."""
        return np.asarray(points) @ self.base_rot.T + self.base_pos

    @property
    def tcp_position(self) -> np.ndarray:
        """The tool centre point (between the Hand-E fingertips) in the robot frame."""
        return self.world_to_robot(self.data.site_xpos[self._tcp_id])

    @property
    def commanded_velocity(self) -> np.ndarray:
        """The joint speeds (rad/s) the velocity actuators are asked for now: the ramped command."""
        return self.data.ctrl[self._actuator_ids].copy()

    @property
    def qpos(self) -> np.ndarray:
        """Joint angles (rad), in ``JOINT_NAMES`` order."""
        return self.data.qpos[self._qpos_adr].copy()

    # ------------------------------------------------------------- GoalEnv API
    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """Sparse reward: 0 where the TCP is within ``distance_threshold`` of the target, else -1 (batched)."""
        distance = np.linalg.norm(np.asarray(achieved_goal) - self._target_position(np.asarray(desired_goal)), axis=-1)
        return -(distance > self.distance_threshold).astype(np.float32)

    def compute_terminated(self, achieved_goal: Any, desired_goal: Any, info: Any) -> bool:
        """Never: reaching the target does not end the episode (the policy has to stay there)."""
        return False

    def compute_truncated(self, achieved_goal: Any, desired_goal: Any, info: Any) -> bool:
        """Never by itself: the registered ``TimeLimit`` truncates."""
        return False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        super().reset(seed=seed)
        self._reset_sim()
        self.goal = self._sample_goal()
        self._render_callback()
        mujoco.mj_forward(self.model, self.data)
        obs = self._get_obs()
        if self.render_mode == "human":
            self.render()
        return obs, {"is_success": self._is_success(obs["achieved_goal"], self.goal)}

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict[str, Any]]:
        action = self._check_action(action)
        if self.action_delay:
            # The action applied now is the one chosen action_delay steps ago (zeros at the episode start).
            applied = self._pending_actions[0].copy()
            self._pending_actions[:-1] = self._pending_actions[1:]
            self._pending_actions[-1] = action
            action = applied
        self._set_action(action)
        if self.max_joint_acceleration is None:
            mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        else:
            self._ramp_and_step(self.data.ctrl[self._actuator_ids].copy())
        self._step_callback()
        self._render_callback()
        # mj_step leaves the poses of the start of its last substep; refresh them for the observation.
        mujoco.mj_kinematics(self.model, self.data)
        obs = self._get_obs()
        info = {"is_success": self._is_success(obs["achieved_goal"], self.goal)}
        reward = float(self.compute_reward(obs["achieved_goal"], self.goal, info))
        terminated = self.compute_terminated(obs["achieved_goal"], self.goal, info)
        truncated = self.compute_truncated(obs["achieved_goal"], self.goal, info)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            if self._renderer is None:
                self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
            self._renderer.update_scene(self.data, camera=self.camera_name)
            return self._renderer.render()
        if self.render_mode == "human":
            if self._viewer is None:
                _check_display()
                from mujoco import viewer  # needs a display: imported only when a window is asked for

                before = set(threading.enumerate())
                self._viewer = viewer.launch_passive(self.model, self.data)
                # The window lives in a daemon thread of MuJoCo's; close() joins it (see there).
                self._viewer_threads = [t for t in threading.enumerate() if t not in before]
                # An env left open at exit is closed first: atexit runs this before MuJoCo's glfw.terminate,
                # registered while the window opened.
                atexit.register(self.close)
            self._viewer.sync()
        return None

    def __getstate__(self) -> dict[str, Any]:
        # Pickled (an epoch checkpoint): without the renderer's OpenGL context or the viewer's window
        # and threads; render() makes them again.
        state = self.__dict__.copy()
        state.update(_renderer=None, _viewer=None, _viewer_threads=[])
        return state

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._viewer is not None:
            # The passive viewer's close() only asks its thread to stop. Left running, that thread still
            # tears down its GL context while the interpreter exits and GLFW's atexit terminate runs:
            # a segfault after the script's last line, now and then. Waiting for it makes close() final.
            atexit.unregister(self.close)
            self._viewer.close()
            self._viewer = None
            for thread in self._viewer_threads:
                thread.join(timeout=30)
            self._viewer_threads = []

    # ------------------------------------------------------- template methods
    def _check_action(self, action: Any) -> np.ndarray:
        array = np.asarray(action, dtype=np.float64)
        if array.shape != self.action_space.shape:
            raise ValueError(
                f"The action must have shape {self.action_space.shape} (one velocity command per joint "
                f"{', '.join(JOINT_NAMES)}), got shape {array.shape}."
            )
        if not np.all(np.isfinite(array)):
            raise ValueError(f"The action contains NaN or inf: {array}; check the policy's outputs.")
        # Out-of-range actions are clipped (as gymnasium_robotics does), not rejected.
        return np.clip(array, -1.0, 1.0)

    def _set_action(self, action: np.ndarray) -> None:
        """Joint-velocity command: action times ``action_scale`` (rad/s), slowed down near the joint limits."""
        velocity = action * self.action_scale
        # Like the UR controller, never command a joint past its limit within this control period:
        # MuJoCo's limits are soft, and a joint arriving at full speed would overshoot by ~0.015 rad.
        q = self.data.qpos[self._qpos_adr]
        low, high = self.joint_range[:, 0] - q, self.joint_range[:, 1] - q
        velocity = np.clip(velocity, low / self.dt, high / self.dt)
        if self.max_joint_acceleration is not None:
            # With a bounded deceleration the arm must start braking early: no faster towards a limit
            # than the speed from which it can still stop before it, sqrt(2 a d).
            brake = np.sqrt(2.0 * self.max_joint_acceleration * np.maximum(np.stack([-low, high]), 0.0))
            velocity = np.clip(velocity, -brake[0], brake[1])
        self.data.ctrl[self._actuator_ids] = velocity

    def _ramp_and_step(self, target: np.ndarray) -> None:
        """
        Physics steps towards the commanded joint speeds ``target`` at the bounded acceleration.

        As ``speedj``: every physics step moves the command along the straight line to ``target`` by
        at most ``max_joint_acceleration * timestep`` on the joint with the furthest to go. Once the
        command has arrived, the rest of the env step runs in one ``mj_step`` call.
        """
        assert self.max_joint_acceleration is not None
        start = self._commanded_velocity
        error = target - start
        largest = float(np.max(np.abs(error)))
        max_change = self.max_joint_acceleration * self.model.opt.timestep
        ramp_steps = min(int(np.ceil(largest / max_change)), self.n_substeps) if largest > 0 else 0
        for k in range(1, ramp_steps + 1):
            self.data.ctrl[self._actuator_ids] = start + min(k * max_change / largest, 1.0) * error
            mujoco.mj_step(self.model, self.data)
        if ramp_steps < self.n_substeps:
            mujoco.mj_step(self.model, self.data, nstep=self.n_substeps - ramp_steps)
        self._commanded_velocity = self.data.ctrl[self._actuator_ids].copy()

    def _reset_sim(self) -> None:
        """Home pose plus uniform noise, at rest; the joint ranges are respected; no command pending."""
        self._pending_actions[:] = 0.0
        self._commanded_velocity = np.zeros(len(JOINT_NAMES))
        mujoco.mj_resetData(self.model, self.data)
        noise = self.np_random.uniform(-self.initial_qpos_noise, self.initial_qpos_noise, size=len(JOINT_NAMES))
        self.data.qpos[self._qpos_adr] = np.clip(HOME_QPOS + noise, self.joint_range[:, 0], self.joint_range[:, 1])

    def _get_obs(self) -> dict[str, np.ndarray]:
        data = self.data
        tcp = self.world_to_robot(data.site_xpos[self._tcp_id])
        parts = [
            data.xpos[self._link_ids].ravel(),  # link positions, world frame (6 x 3)
            data.xmat[self._link_ids][:, _ROT6D_COLUMNS].ravel(),  # link orientations, rotation 6D (6 x 6)
            data.qpos[self._qpos_adr],  # joint angles, rad (raw: the +-2 pi ranges make sin/cos ambiguous)
            tcp,  # TCP, robot frame
        ]
        # No copy of the goal here (GoalEnv convention, as gymnasium_robotics' Fetch tasks): HER rewrites
        # desired_goal only, so a copy would show relabelled samples two targets. The policy reads
        # (observation, desired_goal) per step, so it sees the goal all the same.
        if self.include_velocities:
            parts.append(data.qvel[self._qvel_adr])
        return {"observation": np.concatenate(parts), "achieved_goal": tcp, "desired_goal": self.goal.copy()}

    def _target_position(self, desired_goal: np.ndarray) -> np.ndarray:
        """The point the TCP must reach, from a (batch of) desired goal(s); the first three entries."""
        return desired_goal[..., :3]

    def _is_success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> float:
        distance = np.linalg.norm(achieved_goal - self._target_position(desired_goal), axis=-1)
        return float(distance <= self.distance_threshold)

    def _sample_goal(self) -> np.ndarray:
        """A new desired goal in the robot frame."""
        raise NotImplementedError

    def _step_callback(self) -> None:
        """Called after the physics of every step (moving goals go here)."""

    def _render_callback(self) -> None:
        """Put the target marker on the target (mocap pose; seen by the next kinematics pass)."""
        self.data.mocap_pos[self._target_mocap] = self.robot_to_world(self._target_position(self.goal))
