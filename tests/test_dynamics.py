"""UR3 joint dynamics: bounded joint acceleration (as speedj) and action delay, on every task."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import conther_envs
from conther_envs import UR3_JOINT_ACCELERATION
from sb3_conther import ContextWindowWrapper
from tests import machine

IDS = [task[0] for task in conther_envs.TASKS]
DATA = Path(__file__).parent / "data"
#: The machines the fingerprints were recorded on, each named by what decides its rounding (tests/machine.py).
FINGERPRINT_MACHINES = json.loads((DATA / "fingerprints_0.3.0.json").read_text())["machines"]
#: Largest amount (rad/s) by which the velocity servo's joint speeds were seen to change faster than
#: the ramp they follow (0.0064 at 5 rad/s^2: inertial coupling between joints that accelerate
#: together), with margin. The commanded speeds themselves obey the bound to rounding.
SERVO_TRACKING = 0.01


def joint_speeds(env: Any) -> np.ndarray:
    return env.data.qvel[env._qvel_adr].copy()


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("acceleration", [UR3_JOINT_ACCELERATION, 2.0, 12.0])
def test_speed_changes_at_most_the_acceleration_bound(env_id: str, acceleration: float) -> None:
    env = gym.make(env_id, max_joint_acceleration=acceleration).unwrapped
    env.reset(seed=1)
    assert env.max_joint_acceleration == acceleration
    bound = acceleration * env.dt
    # From home, a motion that touches neither the table nor a joint limit (either would stop a joint at once).
    action = np.array([0.8, -0.5, 0.6, 0.3, -0.3, 0.6])
    target = action * env.action_scale
    speeds, commands = [joint_speeds(env)], [env.commanded_velocity]
    for _ in range(int(np.ceil(np.max(np.abs(target)) / bound)) + 3):
        env.step(action)
        speeds.append(joint_speeds(env))
        commands.append(env.commanded_velocity)
    command_change = np.abs(np.diff(commands, axis=0))
    # The arm's own speeds follow the ramp until it could first reach the table (10 steps here).
    speed_change = np.abs(np.diff(speeds[:11], axis=0))
    assert command_change.max() <= bound + 1e-12
    assert speed_change.max() <= bound + SERVO_TRACKING
    # The leading joint ramps at the bound until it arrives; the command reaches the target and stays.
    leading = int(np.argmax(np.abs(target)))
    np.testing.assert_allclose(command_change[0, leading], bound, rtol=1e-9)
    np.testing.assert_allclose(commands[-1], target, atol=1e-12)
    # All joints arrive together (speedj's straight line in joint-speed space).
    first = [np.argmax(np.all(np.abs(np.array(commands) - target) < 1e-12, axis=1))]
    assert first[0] == int(np.ceil(np.max(np.abs(target)) / bound))


@pytest.mark.parametrize("env_id", ["UR3Reach-v0", "UR3Circle-v0"])
def test_ideal_servo_is_0_1_0_exactly(env_id: str) -> None:
    """max_joint_acceleration=None: the same joint positions, bit for bit, as sb3_conther 0.1.0 gave (tests/data)."""
    recorded = np.load(DATA / "servo_0.1.0_qpos.npz")
    name = env_id.split("-")[0]
    env = gym.make(env_id, max_joint_acceleration=None).unwrapped
    env.reset(seed=7)
    qpos = [env.qpos]
    for action in recorded[f"{name}_actions"]:
        env.step(action)
        qpos.append(env.qpos)
    # Bit for bit where the machine is one the fingerprints were recorded on (checked there); elsewhere another
    # CPU may round MuJoCo's steps differently, and the same motion holds to far below a micrometre.
    record, _ = machine.bit_for_bit_with(FINGERPRINT_MACHINES, machine.identity())
    if record is not None:
        np.testing.assert_array_equal(np.array(qpos), recorded[f"{name}_qpos"])
    else:
        np.testing.assert_allclose(np.array(qpos), recorded[f"{name}_qpos"], rtol=0, atol=1e-9)
    # and the default dynamics differ from it
    env = gym.make(env_id).unwrapped
    env.reset(seed=7)
    env.step(recorded[f"{name}_actions"][0])
    assert not np.allclose(env.qpos, recorded[f"{name}_qpos"][1])


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("delay", [1, 3])
def test_action_delay_applies_the_action_of_step_t_minus_d(env_id: str, delay: int) -> None:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(12, 6))
    delayed = gym.make(env_id, action_delay=delay).unwrapped
    direct = gym.make(env_id).unwrapped
    for env in (delayed, direct):
        env.reset(seed=3)
    start = delayed.qpos
    # Zeros before: the arm holds still for the first d steps (gravity compensated, at rest).
    for t in range(delay):
        delayed.step(actions[t])
        np.testing.assert_allclose(delayed.qpos, start, atol=1e-6)
    # Then it moves as an undelayed arm that got the same actions d steps later.
    for _ in range(delay):
        direct.step(np.zeros(6))
    for t in range(delay, len(actions)):
        delayed.step(actions[t])
        direct.step(actions[t - delay])
        np.testing.assert_allclose(delayed.qpos, direct.qpos, atol=1e-6)
    # reset clears the pending actions, and a seeded reset is deterministic.
    first = delayed.reset(seed=5)[0]
    again = gym.make(env_id, action_delay=delay).unwrapped.reset(seed=5)[0]
    for key in first:
        np.testing.assert_array_equal(first[key], again[key])
    np.testing.assert_array_equal(delayed._pending_actions, 0.0)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"max_joint_acceleration": -1.0}, "max_joint_acceleration"),
        ({"max_joint_acceleration": 0.0}, "max_joint_acceleration"),
        ({"max_joint_acceleration": float("nan")}, "max_joint_acceleration"),
        ({"max_joint_acceleration": float("inf")}, "max_joint_acceleration"),
        ({"max_joint_acceleration": "5"}, "max_joint_acceleration"),
        ({"action_delay": -1}, "action_delay"),
        ({"action_delay": 1.5}, "action_delay"),
        ({"action_delay": float("nan")}, "action_delay"),
        ({"action_delay": True}, "action_delay"),
    ],
)
@pytest.mark.parametrize("env_id", ["UR3Reach-v0", "UR3Spiral-v0"])
def test_invalid_dynamics_are_refused_by_name(env_id: str, kwargs: dict[str, Any], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        gym.make(env_id, **kwargs)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("wrap", [False, True], ids=["raw", "context_window"])
def test_check_env_with_real_arm_dynamics(env_id: str, wrap: bool) -> None:
    env: gym.Env = gym.make(env_id, max_joint_acceleration=3.0, action_delay=2).unwrapped
    if wrap:
        env = ContextWindowWrapper(env, context_len=6)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=True)


def test_diagnoses_defaults_are_the_published_tables_settings() -> None:
    """`python -m conther_envs.diagnose` with its defaults gives docs/diagnose.md's numbers (one row, checked)."""
    import re
    from pathlib import Path

    from conther_envs import diagnose

    setting = {"ideal servo (0.1.0)": diagnose.SETTINGS["ideal servo (0.1.0)"]}
    (row,) = diagnose.diagnose(["UR3Reach-v0"], setting, diagnose.EPISODES, diagnose.CONTEXT_LEN, diagnose.EPOCHS)
    published = (Path(__file__).resolve().parents[1] / "docs" / "diagnose.md").read_text()
    line = next(line for line in published.splitlines() if line.startswith("| UR3Reach-v0 | ideal servo"))
    *numbers, samples = (float(x) for x in re.findall(r"\| ([0-9.]+)(?= )", line))
    assert samples == row["samples"]
    assert numbers[0] == pytest.approx(row["reversal_left"], abs=0.005)
    # Both shares come from an MLP fitted with Adam. Rollouts that differ in their last digits (another
    # CPU's kernels, another MuJoCo release: 4.2.0 steps the arm about 1e-4 differently from 4.1.0)
    # refit it as another seed would: over MLP seeds 0-5 this row's window share spans 0.196-0.227
    # (last step 0.228-0.245), and the published one is seed 0's. So to 0.04, the whole span.
    made_with = re.search(r"mujoco ([0-9.]+)", published)
    assert numbers[1:] == pytest.approx([row["last_step"], row["window"]], abs=0.04), (
        f"docs/diagnose.md was computed with mujoco {made_with[1] if made_with else '(not recorded)'}: "
        "if this MuJoCo steps the arm differently, regenerate it with `python -m conther_envs.diagnose --out docs/diagnose.md`"
    )
