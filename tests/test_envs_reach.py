"""UR3Reach-v0 and the UR3 + Hand-E model: API checks, kinematics, control, goals, determinism, rendering."""

from __future__ import annotations

import os

# Offscreen rendering on machines without a display; MuJoCo reads this once, when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import shutil
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import conther_envs
from conther_envs import HOME_QPOS, JOINT_NAMES, SPEED_LIMITS, UR3ReachEnv
from sb3_conther import ContextWindowWrapper

# UR3 standard DH parameters (ros-industrial ur3 physical_parameters.yaml; UR CB3 manual).
DH_D = np.array([0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819])
DH_A = np.array([0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
# The constant transform from the DH base frame to the model's `base` body: a yaw of pi about z
# (the DH x axis points away from the arm's zero pose, the model's towards it). The joint zero
# offsets are all 0 and the `flange` site frame equals the DH tool frame, orientation included.
BASE_FROM_DH = np.diag([-1.0, -1.0, 1.0])


def dh_forward(q: np.ndarray) -> np.ndarray:
    """4x4 pose of the tool flange in the DH base frame."""
    pose = np.eye(4)
    for theta, d, a, alpha in zip(q, DH_D, DH_A, DH_ALPHA, strict=True):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        pose = pose @ np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
        )
    return pose


def make_raw(**kwargs) -> UR3ReachEnv:
    return UR3ReachEnv(**kwargs)


def test_registered() -> None:
    assert "UR3Reach-v0" in gym.registry
    spec = gym.spec("UR3Reach-v0")
    assert spec.max_episode_steps == 50
    assert [task[0] for task in conther_envs.TASKS] == ["UR3Reach-v0", "UR3Sinusoid-v0", "UR3Circle-v0", "UR3Spiral-v0"]


@pytest.mark.parametrize("wrap", [False, True], ids=["raw", "context_window"])
def test_check_env(wrap: bool) -> None:
    env: gym.Env = make_raw()
    if wrap:
        env = ContextWindowWrapper(env, context_len=6)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=True)
    env.close()


def test_spaces_and_observation_layout() -> None:
    env = make_raw()
    obs, info = env.reset(seed=3)
    assert env.action_space.shape == (6,)
    assert obs["observation"].shape == (63,)
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (3,)
    data = env.data
    links = [data.body(name) for name in conther_envs.LINK_NAMES]
    np.testing.assert_allclose(obs["observation"][:18], np.concatenate([link.xpos for link in links]))
    rot6d = np.concatenate([link.xmat.reshape(3, 3)[:, :2].T.ravel() for link in links])
    np.testing.assert_allclose(obs["observation"][18:54], rot6d)
    np.testing.assert_allclose(obs["observation"][54:60], [data.joint(name).qpos[0] for name in JOINT_NAMES])
    np.testing.assert_allclose(obs["observation"][60:63], obs["achieved_goal"])
    # Robot frame: the base stands on the table top (z = 0.75 m) with no rotation.
    np.testing.assert_allclose(obs["achieved_goal"], data.site("tcp").xpos - [0, 0, 0.75], atol=1e-12)
    # The marker shows the target, and never collides.
    np.testing.assert_allclose(data.body("target").xpos, env.robot_to_world(obs["desired_goal"]), atol=1e-12)
    target_geom = env.model.geom("target")
    assert target_geom.contype[0] == 0 and target_geom.conaffinity[0] == 0
    assert info["is_success"] in (0.0, 1.0)

    with_velocities = make_raw(include_velocities=True)
    obs, _ = with_velocities.reset(seed=3)
    obs, *_ = with_velocities.step(np.full(6, 0.3))
    assert obs["observation"].shape == (69,)
    np.testing.assert_allclose(obs["observation"][63:], with_velocities.data.qvel)


def test_tcp_is_between_the_fingers() -> None:
    env = make_raw()
    env.reset(seed=0)
    flange, tcp = env.data.site("flange"), env.data.site("tcp")
    offset = flange.xmat.reshape(3, 3).T @ (tcp.xpos - flange.xpos)
    np.testing.assert_allclose(offset, [0, 0, 0.146], atol=1e-12)
    left, right = env.data.geom("hand_e_finger_left").xpos, env.data.geom("hand_e_finger_right").xpos
    assert np.linalg.norm((left + right) / 2 - tcp.xpos) < 0.02


def test_flange_matches_ur3_dh_kinematics() -> None:
    env = make_raw()
    model, data = env.model, mujoco.MjData(env.model)
    rng = np.random.default_rng(0)
    base = model.body("base").id
    for _ in range(200):
        q = rng.uniform(env.joint_range[:, 0], env.joint_range[:, 1])
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        base_rot = data.xmat[base].reshape(3, 3)
        position = base_rot.T @ (data.site("flange").xpos - data.xpos[base])
        rotation = base_rot.T @ data.site("flange").xmat.reshape(3, 3)
        expected = dh_forward(q)
        np.testing.assert_allclose(position, BASE_FROM_DH @ expected[:3, 3], atol=1e-3)
        np.testing.assert_allclose(rotation, BASE_FROM_DH @ expected[:3, :3], atol=1e-6)


def test_velocity_tracking() -> None:
    # The ideal servo (0.1.0's, max_joint_acceleration=None); the default ramp is tested in test_dynamics.py.
    env = make_raw(initial_qpos_noise=0.0, max_joint_acceleration=None)
    np.testing.assert_allclose(env.action_scale, np.deg2rad([135, 135, 135, 135, 135, 90]))
    assert np.all(env.action_scale <= SPEED_LIMITS)
    for action in (np.full(6, 0.5), np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0]), np.array([-0.7, -0.3, 0.6, 0.9, -0.4, 0.2])):
        env.reset(seed=0)
        for step in range(5):
            env.step(action)
            error = np.abs(env.data.qvel - action * env.action_scale)
            if step >= 1:
                # Steady state from the second step (40 ms) on: measured at most 0.025 rad/s (1.4 deg/s,
                # about 1% of the largest command), the Coriolis torques over the finite velocity gain.
                assert error.max() < 0.03, (action, step, error)


def test_joint_limits_hold_under_saturating_actions() -> None:
    env = make_raw()
    low, high = env.joint_range[:, 0], env.joint_range[:, 1]
    assert np.allclose(low, [-2 * np.pi, -np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi], atol=1e-4)
    assert np.allclose(high, [2 * np.pi, 0.0, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi], atol=1e-4)
    reached_low, reached_high = np.zeros(6, bool), np.zeros(6, bool)
    actions = [sign * np.eye(6)[joint] for joint in range(6) for sign in (1.0, -1.0)] + [np.ones(6), -np.ones(6)]
    for action in actions:
        env.reset(seed=1)
        for _ in range(120):  # 4.8 s: long enough for wrist_3 (90 deg/s) to cross its range
            env.step(action)
            q = env.data.qpos
            # Limits are soft constraints in MuJoCo; with the limit-aware command and the stiff
            # solreflimit the overshoot measured 0.002 rad.
            assert np.all(q >= low - 0.005) and np.all(q <= high + 0.005), (action, q)
            reached_low |= q <= low + 0.01
            reached_high |= q >= high - 0.01
    # The elbow and wrist_1 are stopped by self-contact before their limits; the others reach both ends.
    assert reached_low[[0, 1, 4, 5]].all() and reached_high[[0, 1, 4, 5]].all(), (reached_low, reached_high)


def test_goals_lie_in_the_torus_and_within_reach() -> None:
    env = make_raw()
    env.reset(seed=0)
    goals = np.concatenate([env.sample_torus_points(10_000), np.array([env.reset()[0]["desired_goal"] for _ in range(50)])])
    radius = np.linalg.norm(goals[:, :2], axis=1)
    assert radius.min() >= 0.2 and radius.max() <= 0.4
    assert goals[:, 2].min() >= 0.05 and goals[:, 2].max() <= 0.35
    # The torus is covered all the way round and across, not only at its edges.
    angles = np.arctan2(goals[:, 1], goals[:, 0])
    assert np.histogram(angles, bins=8, range=(-np.pi, np.pi))[0].min() > 1000
    shoulder = np.array([0.0, 0.0, DH_D[0]])
    assert np.linalg.norm(goals - shoulder, axis=1).max() < 0.45


def test_goals_are_reachable_by_inverse_kinematics() -> None:
    """Damped least squares from the home pose reaches every sampled target to 5 mm, inside the joint ranges."""
    env = make_raw()
    env.reset(seed=5)
    model, data = env.model, mujoco.MjData(env.model)
    jacp = np.zeros((3, model.nv))
    tcp = model.site("tcp").id
    low, high = env.joint_range[:, 0], env.joint_range[:, 1]
    # The torus' corners: nearest and farthest radius at the lowest and highest height, plus random points.
    corners = np.array([[r, 0.0, z] for r in (0.2, 0.4) for z in (0.05, 0.35)])
    for goal in np.concatenate([corners, env.sample_torus_points(16)]):
        target = env.robot_to_world(goal)
        data.qpos[:] = HOME_QPOS
        data.qpos[0] = np.arctan2(goal[1], goal[0])  # face the target first, as a reaching arm would
        for _ in range(300):
            mujoco.mj_kinematics(model, data)
            error = target - data.site_xpos[tcp]
            if np.linalg.norm(error) < 5e-3:
                break
            mujoco.mj_comPos(model, data)
            mujoco.mj_jacSite(model, data, jacp, None, tcp)
            step = jacp.T @ np.linalg.solve(jacp @ jacp.T + 1e-4 * np.eye(3), error)
            data.qpos[:] = np.clip(data.qpos + 0.5 * step, low, high)
        assert np.linalg.norm(error) < 5e-3, goal


def test_reward_success_and_fixed_length_episodes() -> None:
    env = gym.make("UR3Reach-v0")
    obs, _ = env.reset(seed=2)
    rng = np.random.default_rng(2)
    for step in range(50):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 6))
        distance = np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"])
        assert reward == (0.0 if distance <= 0.1 else -1.0)
        assert isinstance(info["is_success"], float) and info["is_success"] == float(distance <= 0.1)
        assert not terminated
        assert truncated == (step == 49)
    # Batched over any leading axes (HER relabels a batch at once).
    achieved, desired = rng.uniform(-0.5, 0.5, (4, 7, 3)), rng.uniform(-0.5, 0.5, (4, 7, 3))
    rewards = env.unwrapped.compute_reward(achieved, desired, {})
    assert rewards.shape == (4, 7)
    np.testing.assert_array_equal(rewards, np.where(np.linalg.norm(achieved - desired, axis=-1) <= 0.1, 0.0, -1.0))
    near = env.unwrapped.compute_reward(np.zeros(3), np.array([0.0, 0.0, 0.05]), {})
    assert near == 0.0
    strict = UR3ReachEnv(distance_threshold=0.02)
    assert strict.compute_reward(np.zeros(3), np.array([0.0, 0.0, 0.05]), {}) == -1.0
    env.close()


def test_same_seed_same_trajectory() -> None:
    def rollout(seed: int) -> np.ndarray:
        env = make_raw()
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        frames = [obs["observation"]]
        for _ in range(30):
            obs, *_ = env.step(env.action_space.sample())
            frames.append(obs["observation"])
        return np.array(frames)

    np.testing.assert_array_equal(rollout(7), rollout(7))
    assert not np.allclose(rollout(7)[0], rollout(8)[0])
    # The home pose gets noise, at most initial_qpos_noise per joint.
    env = make_raw(initial_qpos_noise=0.05)
    starts = np.array([env.reset(seed=s)[0]["observation"][54:60] for s in range(20)])
    assert np.abs(starts - HOME_QPOS).max() <= 0.05 and starts.std(axis=0).min() > 0.005


def test_bad_inputs_raise_clear_errors() -> None:
    env = make_raw()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        env.step(np.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="render_mode"):
        make_raw(render_mode="window")
    for threshold in (0.0, -0.1):
        with pytest.raises(ValueError, match="distance_threshold"):
            make_raw(distance_threshold=threshold)
    # Out-of-range actions are clipped, not rejected: the command ramps towards action 1, not 5.
    env.step(np.full(6, 5.0))
    np.testing.assert_allclose(
        env.data.ctrl, env.action_scale * (env.max_joint_acceleration * env.dt) / env.action_scale.max()
    )
    ideal = make_raw(max_joint_acceleration=None)
    ideal.reset(seed=0)
    ideal.step(np.full(6, 5.0))
    np.testing.assert_allclose(ideal.data.ctrl, ideal.action_scale)


_RENDER_SCRIPT = """
import numpy as np
from conther_envs import UR3ReachEnv
env = UR3ReachEnv(render_mode="rgb_array", width=160, height=120)
env.reset(seed=0)
frame = env.render()
assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8, frame.shape
assert frame.std() > 10, "blank frame"
env.close()
"""


def test_rgb_array_render() -> None:
    try:
        env = make_raw(render_mode="rgb_array", width=160, height=120)
        env.reset(seed=0)
        frame = env.render()
        env.close()
    except Exception as error:  # any GL failure: retry in a fresh process with EGL
        result = subprocess.run(
            [sys.executable, "-c", _RENDER_SCRIPT], env={**os.environ, "MUJOCO_GL": "egl"}, capture_output=True, text=True
        )
        if result.returncode != 0:
            pytest.skip(f"No OpenGL backend for offscreen rendering ({error}; with MUJOCO_GL=egl: {result.stderr[-300:]})")
        return
    assert frame is not None and frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 10, "blank frame"
    # The red target marker is in view.
    assert np.any((frame[..., 0] > 150) & (frame[..., 1] < 80) & (frame[..., 2] < 80))


_HUMAN_SCRIPT = """
import atexit
import threading
import gymnasium as gym
import conther_envs
env = gym.make("UR3Reach-v0", render_mode="human")
try:
    env.reset(seed=0)
except RuntimeError as error:
    print("RuntimeError:", error)
else:
    env.step(env.action_space.sample())
    env.close()
    print("rendered; threads left after close:", threading.active_count() - 1)
    # One left open: exit closes it before GLFW ends (atexit runs this function after the env's handler).
    atexit.register(lambda: print("threads left at exit:", threading.active_count() - 1, flush=True))
    left_open = gym.make("UR3Reach-v0", render_mode="human")
    left_open.reset(seed=1)
"""


def test_human_render_without_a_display_raises_instead_of_ending_the_process() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run([sys.executable, "-c", _HUMAN_SCRIPT], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]  # the process survives
    assert "RuntimeError: render_mode='human' opens a window, but this machine has no display" in result.stdout
    assert "render_mode='rgb_array'" in result.stdout and "MUJOCO_GL=egl" in result.stdout


def test_human_render_with_a_display_that_cannot_be_opened_raises() -> None:
    # A display number no X server listens on: GLFW cannot connect, and the env says so instead of dying.
    free = next(n for n in range(171, 300) if not Path(f"/tmp/.X11-unix/X{n}").exists())
    env = {k: v for k, v in os.environ.items() if k not in ("WAYLAND_DISPLAY", "XDG_SESSION_TYPE", "MUJOCO_GL")}
    env |= {"DISPLAY": f":{free}", "PYGLFW_LIBRARY_VARIANT": "x11"}  # GLFW's X11 library, whose words are asserted
    result = subprocess.run([sys.executable, "-c", _HUMAN_SCRIPT], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]  # the process survives
    assert f"RuntimeError: render_mode='human' opens a window, but the display ':{free}' cannot be opened" in result.stdout
    assert f"Failed to open display :{free}" in result.stdout and "render_mode='rgb_array'" in result.stdout


@pytest.mark.skipif(shutil.which("Xvfb") is None, reason="Xvfb (Debian package xvfb) is not installed")
def test_human_render_under_xvfb() -> None:
    display = ":97"
    server = subprocess.Popen(["Xvfb", display, "-screen", "0", "640x480x24"], stderr=subprocess.DEVNULL)
    try:
        socket, deadline = Path("/tmp/.X11-unix/X97"), time.monotonic() + 30
        while not socket.exists() and time.monotonic() < deadline:  # the server accepts clients once this exists
            time.sleep(0.1)
        env = {**os.environ, "DISPLAY": display}
        env.pop("MUJOCO_GL", None)  # the window's own GL (GLX), not EGL
        command = [sys.executable, "-c", _HUMAN_SCRIPT]
        for _ in range(3):
            # On a loaded machine Xvfb's software GLX now and then refuses the new window's first buffer
            # swap (GLXBadDrawable, an X error that ends the client) or stalls it: the server's hiccup, not
            # the env's, so up to three tries. A display-less env never gets here (the test above).
            try:
                result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=60)
            except subprocess.TimeoutExpired as error:
                result = subprocess.CompletedProcess(command, -9, str(error.stdout or ""), "timed out (GLXBadDrawable?)")
                continue
            if "GLXBadDrawable" not in result.stderr:
                break
        assert result.returncode == 0 and "rendered" in result.stdout, result.stdout[-1000:] + result.stderr[-2000:]
        # close() waits for MuJoCo's viewer thread; one still running at exit crashed the process (SIGSEGV).
        assert "threads left after close: 0" in result.stdout, result.stdout[-1000:]
        assert "threads left at exit: 0" in result.stdout, result.stdout[-1000:]
    finally:
        server.terminate()
        server.wait()
