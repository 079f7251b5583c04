"""The committed trained agent (``demo/``): it loads, it reaches goals, and ``make demo``'s command films it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import conther_envs  # noqa: F401
from sb3_conther import CONTHER, ContextWindowWrapper

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "demo" / "conther" / "UR3Reach-v0_1"


def test_the_demo_model_is_small_and_reaches_goals() -> None:
    path = RUN / "UR3Reach-v0.zip"
    assert path.stat().st_size < 8e6, f"{path} is {path.stat().st_size / 1e6:.1f} MB"
    env = ContextWindowWrapper(gym.make("UR3Reach-v0"), context_len=6)
    model = CONTHER.load(path, env=env)
    reached = []
    for seed in range(100, 120):  # goals the training never validated on
        obs, _ = env.reset(seed=seed)
        for _ in range(50):
            obs, _, _, _, info = env.step(model.predict(obs, deterministic=True)[0])
        reached.append(info["is_success"])
    # Uniformly random actions end within 0.1 m of none of these 20 goals; the trained policy, of most.
    assert np.mean(reached) >= 0.6, reached


def test_make_demos_command_writes_a_video(tmp_path: Path) -> None:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    command = [sys.executable, "-m", "sb3_conther", "record_video", "--algo", "conther", "--env", "UR3Reach-v0"]
    command += ["-f", str(ROOT / "demo"), "-n", "20", "--seed", "0", "-o", str(tmp_path), "--no-render"]
    result = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    (video,) = tmp_path.rglob("*.mp4")
    assert video.stat().st_size > 10_000
    recipe = (ROOT / "Makefile").read_text().split("\ndemo: setup\n", 1)[1].split("\n\n", 1)[0]
    assert "-m sb3_conther record_video --algo conther --env UR3Reach-v0 -f demo" in recipe  # the command tested here
