#!/bin/sh
# Which package index `make setup` takes torch from: prints the URL for pip's --index-url (nothing: pip's own
# index) and, on stderr, which build that gives and why.
#   TORCH_INDEX=auto (default): a machine with nvidia-smi gets pip's own index (on Linux x86_64 from PyPI, the
#     CUDA build); one without gets the CPU-only build from TORCH_CPU_INDEX if that index answers within 3 s,
#     else pip's own index (where a machine has a local CPU wheel, that one; elsewhere the CUDA build).
#   TORCH_INDEX= (empty): pip's own index.   TORCH_INDEX=URL: that index.
set -u
choice=${TORCH_INDEX-auto}
cpu_index=${TORCH_CPU_INDEX:-https://download.pytorch.org/whl/cpu}
if [ "$choice" != auto ]; then
    if [ -n "$choice" ]; then echo "torch: from $choice (TORCH_INDEX)" >&2; else echo "torch: from pip's own index (TORCH_INDEX empty)" >&2; fi
    printf '%s\n' "$choice"
    exit 0
fi
if command -v nvidia-smi >/dev/null 2>&1; then
    echo "torch: nvidia-smi found, so pip's own index (on Linux from PyPI, the CUDA build); TORCH_INDEX=$cpu_index for the CPU-only one" >&2
    exit 0
fi
if command -v curl >/dev/null 2>&1 && curl -fsS --max-time 3 -o /dev/null "$cpu_index/torch/" 2>/dev/null; then
    echo "torch: no nvidia-smi here, so the CPU-only build from $cpu_index (TORCH_INDEX= for pip's own index)" >&2
    printf '%s\n' "$cpu_index"
    exit 0
fi
echo "torch: no nvidia-smi here, but $cpu_index does not answer: pip's own index (a local CPU wheel where there is one; from PyPI on Linux, the CUDA build)" >&2
