"""The API reference (docs/api) builds from the docstrings with Sphinx, warnings as errors, as `make docs` does."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.skipif(importlib.util.find_spec("sphinx") is None, reason="sphinx is not installed (the docs extra)")
def test_api_docs_build_without_warnings(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "docs/api", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]

    index = (tmp_path / "index.html").read_text(encoding="utf-8")
    footer = "Copyright 2026, sb3-conther contributors."
    assert f"&#169; {footer}" in index or f"© {footer}" in index
    algorithm = (tmp_path / "algorithm.html").read_text(encoding="utf-8")
    assert 'id="sb3_conther.conther.CONTHER"' in algorithm
    assert "target_update" in algorithm
    buffer = (tmp_path / "buffer.html").read_text(encoding="utf-8")
    assert 'id="sb3_conther.core.buffers.ContextHerReplayBuffer"' in buffer
    assert 'id="sb3_conther.core.wrappers.ContextWindowWrapper"' in buffer
    # The tasks' Markdown cards come out as tables, not as reST line blocks.
    tasks = (tmp_path / "tasks.html").read_text(encoding="utf-8")
    assert 'id="conther_envs.reach.UR3ReachEnv"' in tasks
    assert "shoulder_pan" in tasks and "<table" in tasks
