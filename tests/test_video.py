"""Videos of windowed models through rl_zoo3's own record_video (``zoo_plugin.py record_video``), offscreen."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
#: Steps recorded. SB3's VecVideoRecorder hands moviepy the reset frame and one frame per step (13),
#: and moviepy 2.2 writes one fewer: it sums 1/fps per frame, 13 x 0.04 s comes to 0.51999 s, and
#: the frame at t = 0.52 s falls outside the clip. So the file holds STEPS frames.
STEPS = 12
SIZE = 64  # pixels: a multiple of 16, so that the encoder keeps the size


def zoo(*args: str) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [sys.executable, str(ROOT / "zoo_plugin.py"), *args], capture_output=True, text=True, env=ENV, timeout=600
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


@pytest.mark.parametrize(
    "env_id",
    [
        "UR3Reach-v0",
        pytest.param("UR3Sinusoid-v0", marks=pytest.mark.slow),
        pytest.param("UR3Circle-v0", marks=pytest.mark.slow),
        pytest.param("UR3Spiral-v0", marks=pytest.mark.slow),
    ],
)
def test_record_video_of_a_windowed_model(tmp_path: Path, env_id: str) -> None:
    """A CONTHER-v1 model (K=6) saved by the zoo, filmed by rl_zoo3's record_video: STEPS frames of a moving arm."""
    policy = "policy_kwargs:dict(concat_last_step=True, d_model=16, ff_dim=16, net_arch=[16])"
    conf = str(ROOT / "hyperparams" / "conther_v1.yml")
    logs = tmp_path / "logs"
    zoo(
        *("train", "--algo", "conther", "--env", env_id, "-conf", conf, "-n", "60", "-f", str(logs)),
        *("--eval-freq", "-1", "--hyperparams", "buffer_size:1000", policy),
    )
    videos = tmp_path / "videos"
    # No MUJOCO_GL given: without a display the plugin picks EGL itself.
    env = {key: value for key, value in ENV.items() if key != "MUJOCO_GL"}
    result = subprocess.run(
        [
            *(sys.executable, str(ROOT / "zoo_plugin.py"), "record_video", "--algo", "conther", "--env", env_id),
            *("-f", str(logs), "-n", str(STEPS), "-o", str(videos), "--no-render"),
            *("--env-kwargs", f"width:{SIZE}", f"height:{SIZE}"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    (path,) = videos.glob("*.mp4")
    assert path.name == f"final-model-conther-{env_id}-step-0-to-step-{STEPS}.mp4"
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    frames = np.stack([np.frombuffer(frame, np.uint8).reshape(SIZE, SIZE, 3) for frame in reader])
    assert meta["size"] == (SIZE, SIZE) and meta["fps"] == 25.0  # the env's render_fps: 1 / (0.04 s control step)
    assert frames.shape == (STEPS, SIZE, SIZE, 3)
    # The arm (and the trajectory tasks' target) moves: the first and the last frame differ.
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5


@pytest.mark.slow  # 50 s here: a training run and a film; test_record_video_of_a_windowed_model covers the recorder
def test_compare_video_films_the_finished_run(tmp_path: Path) -> None:
    """`compare --video N` (what `make train` passes): one MP4 per finished run, of the env's full frame size."""
    out = tmp_path / "runs"
    command = [sys.executable, "-m", "sb3_conther.compare", "--env", "UR3Reach-v0", "--variants", "conther_v1"]
    command += ["--seeds", "0", "--epochs", "1", "--episodes-per-epoch", "1", "--eval-episodes", "1"]
    command += ["--buffer-size", "500", "--out", str(out), "--video", str(STEPS)]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    (path,) = (out / "videos" / "conther_v1_seed_0").glob("*.mp4")
    assert f"video: {path}" in result.stdout
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    assert meta["size"] == (480, 480)  # the UR3 envs' default frame
    assert sum(1 for _ in reader) == STEPS  # as in the record_video test above
