"""Where a run's numbers came from: the machine's speed and CPU, the library versions and the source commit."""

from __future__ import annotations

import platform
import subprocess
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import torch as th

#: The distributions whose releases change a run's numbers; each run's JSON records their versions.
RECORDED = ("sb3-conther", "torch", "stable-baselines3", "mujoco", "gymnasium", "numpy")


def matmul_gflops(size: int = 1024, repeats: int = 5) -> float:
    """This machine's float32 matmul throughput now (GFLOP/s), measured the way benchmarks/update.py does."""
    a, b = th.randn(size, size), th.randn(size, size)
    a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9


def library_versions() -> dict[str, str]:
    """
    The installed versions of :data:`RECORDED` (MuJoCo 4.2.0, for one, steps the UR3 differently from 4.1.0).

    A resumed run's JSON holds those of its last start, the one its wall time covers, and lists the
    earlier starts whose epochs it kept when their versions differ.
    """

    def installed(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:  # run from a checkout without installing it: say so, do not fail the run
            return "not installed"

    return {name: installed(name) for name in RECORDED}


def cpu_model() -> str:
    """The CPU as /proc/cpuinfo names it: vendor, family, model and stepping, then its name (elsewhere: ``platform``)."""
    path = Path("/proc/cpuinfo")
    fields: dict[str, str] = {}
    for line in path.read_text().splitlines() if path.exists() else []:
        if not line.strip():
            break  # the first processor's block is enough: every core of a machine is the same model
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
    if not fields:
        return platform.processor() or platform.machine() or "unknown"
    return (
        f"{fields.get('vendor_id', '?')} family {fields.get('cpu family', '?')} model {fields.get('model', '?')} "
        f"stepping {fields.get('stepping', '?')}: {fields.get('model name', '?')}"
    )


#: What of a checkout decides a run's numbers: ``-dirty`` in :func:`source_commit` means one of these differs.
SOURCE_PATHS = ("sb3_conther", "envs", "hyperparams", "studies", "setup.cfg", "pyproject.toml")


def source_commit() -> str:
    """
    The git commit of the sb3_conther source that runs, with ``-dirty`` if a tracked file of :data:`SOURCE_PATHS`
    differs from it.

    ``unknown`` where the package is not a git checkout (installed from a wheel) or git is missing.
    """
    folder = Path(__file__).resolve().parents[2]
    git = ["git", "-C", str(folder)]
    try:
        top = subprocess.run([*git, "rev-parse", "--show-toplevel"], capture_output=True, text=True, timeout=10)
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() != folder:
            return "unknown"  # installed into a folder that some other repository holds (a venv inside a checkout)
        head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        # The code and the settings that make a run's numbers; not the results and docs that studies rewrite.
        status = [*git, "status", "--porcelain", "--untracked-files=no", "--", *SOURCE_PATHS]
        changed = subprocess.run(status, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return head.stdout.strip() + ("-dirty" if changed.stdout.strip() else "")
