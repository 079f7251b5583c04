"""The built wheel on its own: installed into a fresh venv, it trains from a folder that is not a checkout."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent


def run(command: list[str], cwd: Path, env: dict[str, str], timeout: float = 900) -> str:
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{' '.join(command)}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result.stdout + result.stderr


def test_the_wheel_installed_alone_trains_from_another_folder(tmp_path: Path) -> None:
    env = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(MUJOCO_GL="egl", OMP_NUM_THREADS="1")
    # Built from a copy of the files git has (links kept as links): no stale build/ of the checkout gets in.
    source = tmp_path / "source"
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    for name in filter(None, tracked.split("\0")):
        if (ROOT / name).is_symlink() or (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name, follow_symlinks=False)
    built = tmp_path / "dist"
    # The build backend of this venv (setuptools): nothing is fetched to build.
    wheel_command = [sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation", str(source)]
    said = run([*wheel_command, "-w", str(built)], source, env)
    # setuptools' build output, in full (-v): no deprecation or configuration warning (data folders are packages).
    warned = [line for line in said.splitlines() if "Warning" in line or "warnings.warn" in line or "check.warn" in line]
    assert not warned, "\n".join(warned)
    (wheel,) = built.glob("sb3_conther-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for shipped in (
        "sb3_conther/hyperparams/conther_v1.yml",
        "sb3_conther/studies/reach.yml",
        "conther_envs/assets/ur3_reach.xml",
    ):
        assert shipped in names, f"the wheel lacks {shipped}"
    assert any(name.endswith(".dist-info/licenses/LICENSE") for name in names)

    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", str(venv)], tmp_path, env)
    python = str(venv / "bin" / "python")
    # torch first, the same build as here (a local label such as +cpu included), as the README's set-up does;
    # then the wheel and what it declares.
    run([python, "-m", "pip", "install", "-q", f"torch=={torch.__version__}"], tmp_path, env)
    run([python, "-m", "pip", "install", "-q", str(wheel)], tmp_path, env)
    run([python, "-m", "pip", "check"], tmp_path, env)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = run([python, "-c", "import sb3_conther; print(sb3_conther.__file__)"], elsewhere, env).strip()
    assert where.startswith(str(venv)), f"imported from {where}, not from the installed wheel"

    # RL Zoo through the console script, with the package's own conther_v1.yml (no -conf, no checkout).
    train = [str(venv / "bin" / "sb3-conther-zoo"), "train", "--algo", "conther", "--env", "UR3Reach-v0", "--seed", "0"]
    out = run([*train, "-n", "150", "-f", "logs", "--eval-freq", "-1"], elsewhere, env)
    assert "conther_v1.yml" in out, out[-2000:]
    assert (elsewhere / "logs" / "conther" / "UR3Reach-v0_1" / "UR3Reach-v0.zip").is_file()

    # The comparison, with the variant files it ships: one tiny epoch.
    command = [python, "-m", "sb3_conther.compare", "--env", "UR3Reach-v0", "--variants", "conther_v1", "--seeds", "0"]
    command += ["--epochs", "1", "--episodes-per-epoch", "2", "--eval-episodes", "2", "--buffer-size", "2000", "--out", "runs"]
    run(command, elsewhere, env)
    assert (elsewhere / "runs" / "UR3Reach-v0_summary.md").is_file()

    # A shipped study by name: its results folder is under the current folder.
    status = run([python, "-m", "sb3_conther.study", "status", "reach", "--runs", "runs"], elsewhere, env)
    assert "UR3Reach-v0/conther_v1/seed_0" in status, status[-2000:]
