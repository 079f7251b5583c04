"""The committed trained agent (``demo/``): it loads, it reaches goals, and ``make demo``'s command films it."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "demo" / "conther" / "UR3Reach-v0_1"
_spec = importlib.util.spec_from_file_location("demo_goals", ROOT / "demo" / "goals.py")
assert _spec is not None and _spec.loader is not None
goals = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(goals)  # demo/ is a folder of files, not a package


def test_the_demo_model_is_small_and_reaches_goals() -> None:
    path = RUN / "UR3Reach-v0.zip"
    assert path.stat().st_size < 8e6, f"{path} is {path.stat().st_size / 1e6:.1f} MB"
    ends = goals.reached(path)
    # Uniformly random actions end within 0.1 m of none of these 20 goals; the trained policy, of most.
    assert len(ends) == 20 and np.mean(ends) >= 0.6, ends


def test_make_demo_prints_how_many_goals_the_agent_reached() -> None:
    result = subprocess.run([sys.executable, str(ROOT / "demo" / "goals.py")], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    (count,) = re.findall(r"^the agent reached (\d+) of 20 goals it never trained on", result.stdout, flags=re.MULTILINE)
    assert int(count) == sum(goals.reached())  # the same episodes, deterministic
    recipe = (ROOT / "Makefile").read_text().split("\ndemo: setup\n", 1)[1].split("\n\n", 1)[0]
    assert "demo/goals.py" in recipe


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
