"""``make setup``'s choice of torch build (tools/torch_index.sh): the CPU-only one where there is no GPU driver."""

from __future__ import annotations

import http.server
import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tools" / "torch_index.sh"


def choose(tmp_path: Path, gpu: bool = False, **env: str) -> tuple[str, str, float]:
    """Run the script on a PATH that has (or lacks) nvidia-smi; its stdout (the index), stderr (why) and time."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    for tool in ("curl", "sh"):
        found = shutil.which(tool)
        if found and not (bin_dir / tool).exists():
            (bin_dir / tool).symlink_to(found)
    if gpu:
        (bin_dir / "nvidia-smi").write_text("#!/bin/sh\nexit 0\n")
        (bin_dir / "nvidia-smi").chmod(0o755)
    start = time.monotonic()
    result = subprocess.run(
        ["sh", str(SCRIPT)], env={"PATH": str(bin_dir), **env}, capture_output=True, text=True, timeout=60, check=True
    )
    return result.stdout.strip(), result.stderr.strip(), time.monotonic() - start


@pytest.fixture
def index() -> Iterator[str]:
    """A package index on loopback that answers for torch (its page is empty: only the answer matters here)."""

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200 if self.path.rstrip("/").endswith("/torch") else 404)
            self.end_headers()

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/whl/cpu"
    finally:
        server.shutdown()


def closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.skipif(shutil.which("curl") is None, reason="the script asks the CPU index through curl")
def test_no_gpu_driver_takes_the_cpu_build_from_an_index_that_answers(tmp_path: Path, index: str) -> None:
    chosen, why, _ = choose(tmp_path, TORCH_CPU_INDEX=index)
    assert chosen == index
    assert why == f"torch: no nvidia-smi here, so the CPU-only build from {index} (TORCH_INDEX= for pip's own index)"


def test_an_index_that_does_not_answer_is_not_waited_for(tmp_path: Path) -> None:
    unreachable = f"http://127.0.0.1:{closed_port()}/whl/cpu"
    chosen, why, seconds = choose(tmp_path, TORCH_CPU_INDEX=unreachable)
    assert chosen == "" and f"{unreachable} does not answer: pip's own index" in why
    assert seconds < 30  # curl gives up after 3 s; a refused port answers at once


def test_a_gpu_driver_keeps_pips_own_index(tmp_path: Path, index: str) -> None:
    chosen, why, _ = choose(tmp_path, gpu=True, TORCH_CPU_INDEX=index)
    assert chosen == "" and why.startswith("torch: nvidia-smi found, so pip's own index")


def test_torch_index_overrides_the_choice(tmp_path: Path, index: str) -> None:
    assert (
        choose(tmp_path, TORCH_INDEX="https://example.invalid/simple", TORCH_CPU_INDEX=index)[0]
        == "https://example.invalid/simple"
    )
    chosen, why, _ = choose(tmp_path, TORCH_INDEX="", TORCH_CPU_INDEX=index)
    assert chosen == "" and why == "torch: from pip's own index (TORCH_INDEX empty)"


def test_make_setup_takes_torch_from_the_chosen_index() -> None:
    """The Makefile hands the script's answer to pip, and TORCH_INDEX through to the script."""
    makefile = (ROOT / "Makefile").read_text()
    assert "TORCH_INDEX ?= auto" in makefile
    assert 'index=$$(TORCH_INDEX="$(TORCH_INDEX)" sh tools/torch_index.sh)' in makefile
    assert '$${index:+--index-url "$$index"}' in makefile
    assert os.access(SCRIPT, os.R_OK)
