"""
What decides how a machine rounds floats, for the tests that compare bit for bit against stored numbers.

The same code, seeds and torch build give the same bits only where the same kernels run the same way.
torch's CPU capability (AVX2, AVX512) names the vectorised ATen kernels, but not all of what decides
rounding: MKL and oneDNN pick their own code paths and block sizes from the CPU's vendor, model and
caches, so two AVX2 CPUs of different make can sum a matmul in different orders. :func:`identity`
names all of it; a stored number is checked bit for bit only on a machine whose identity equals the
one recorded beside it (:func:`bit_for_bit_with`), and to float tolerance everywhere else.
"""

from __future__ import annotations

import os
import platform
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch as th

from sb3_conther.experiments.provenance import cpu_model

#: The instruction-set extensions MKL, oneDNN and ATen dispatch on (a VM may hide some of a CPU's).
SIMD_FLAGS = (
    "sse4_2", "avx", "f16c", "fma", "avx2", "avx_vnni", "avx512f", "avx512dq", "avx512bw", "avx512vl",
    "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8",
)  # fmt: skip


#: Environment variables that choose MKL's, oneDNN's or ATen's kernels.
KERNEL_ENV = (
    *("MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "MKL_DEBUG_CPU_TYPE"),
    *("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY"),
)


def _cpuinfo(field: str) -> str:
    """A field of the first processor in /proc/cpuinfo ('unknown' where there is none)."""
    path = Path("/proc/cpuinfo")
    for line in path.read_text().splitlines() if path.exists() else []:
        key, _, value = line.partition(":")
        if key.strip() == field:
            return value.strip()
    return "unknown"


def _library(pattern: str) -> str:
    """The line of torch's build configuration that matches ``pattern`` (its version), or 'none'."""
    found = re.search(pattern, th.__config__.show())
    return found.group(1).strip() if found else "none"


def identity() -> dict[str, str]:
    """Everything known to decide float rounding on this machine, each as a string."""
    flags = set(_cpuinfo("flags").split())
    return {
        "torch": th.__version__,
        "arch": platform.machine(),
        "cpu_capability": th.backends.cpu.get_cpu_capability(),
        "cpu": cpu_model(),
        "cache": _cpuinfo("cache size"),
        "simd": " ".join(flag for flag in SIMD_FLAGS if flag in flags) or "unknown",
        "blas": _library(r"Math Kernel Library Version ([^\n]*?)(?: for |\n)"),
        "onednn": _library(r"MKL-DNN (v[^\n]*)"),
        # The physics of the fingerprints' UR3 tasks, and the arrays around them.
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        # Settings that change MKL's and ATen's code paths on the same CPU (MKL_CBWR flips bits, for one).
        "kernel_env": " ".join(f"{name}={os.environ[name]}" for name in KERNEL_ENV if name in os.environ) or "none",
    }


def differences(recorded: Mapping[str, str], here: Mapping[str, str]) -> list[str]:
    """The fields in which ``here`` is not the ``recorded`` machine, each as 'name: here vs recorded'."""
    return [
        f"{key}: {here.get(key, 'unknown')!r} here, {recorded[key]!r} recorded"
        if key in recorded
        else f"{key}: {here.get(key, 'unknown')!r} here, not recorded"
        for key in here
        if recorded.get(key) != here[key]
    ]


def bit_for_bit_with(records: Iterable[Mapping[str, Any]], here: Mapping[str, str]) -> tuple[Mapping[str, Any] | None, str]:
    """
    The record (a mapping with a ``machine`` identity) written on this very machine, and why not if none is.

    Returns ``(record, "")`` when one record's identity equals ``here`` in every field, else ``(None, reason)``
    where the reason names the fields that differ from the closest record.
    """
    records = list(records)
    for record in records:
        if not differences(record["machine"], here):
            return record, ""
    if not records:
        return None, "no record"
    closest = min((differences(record["machine"], here) for record in records), key=len)
    return None, "; ".join(closest)
