"""Which floating-point precisions this CPU computes natively, and the guard that refuses the rest.

bfloat16 matmuls are fast only where the CPU has bf16 instructions (Intel AMX / AVX-512 BF16,
AMD Zen 4+ AVX-512 BF16). Elsewhere oneDNN emulates them: on the 2-core AMD EPYC (AVX2 + FMA)
this project develops on, a bf16 matmul ran at ~1 GFLOP/s against 85-89 GFLOP/s in fp32
(issue 17), so a ``precision = "bf16"`` run would crawl. Nothing in the package picks bf16 by
itself; a config that asks for it is refused, before any work, on a CPU without it.

Detection reads the CPU flags (``/proc/cpuinfo``: ``avx512_bf16``, ``amx_bf16``); where there
is no such file (macOS, Windows) it falls back to a ~50 ms probe timing a bf16 matmul against
an fp32 one. ``PLDT_BENCH_NATIVE_BF16=0/1`` overrides both (tests, or a CPU the flags misreport).
"""

from __future__ import annotations

import functools
import os
import time
from pathlib import Path

from pldt_bench.errors import BenchError

PRECISIONS = ("fp32", "bf16")
BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> set[str] | None:
    """The CPU's feature flags from /proc/cpuinfo, or None where it cannot be read."""
    try:
        text = cpuinfo.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return None


def _probe_bf16(n: int = 256) -> bool:
    """True when an n×n bf16 matmul is at least half as fast as fp32 (about 50 ms at worst)."""
    import torch

    a = torch.randn(n, n, generator=torch.Generator().manual_seed(0))
    timings = []
    for t in (a, a.bfloat16()):
        t @ t  # warm-up (oneDNN picks its kernel)
        start = time.perf_counter()
        for _ in range(3):
            t @ t
        timings.append(time.perf_counter() - start)
    return timings[1] <= 2 * timings[0]


@functools.cache
def native_bf16() -> bool:
    """Whether this CPU computes bf16 matmuls natively (cached for the process)."""
    forced = os.environ.get("PLDT_BENCH_NATIVE_BF16")
    if forced in ("0", "1"):
        return forced == "1"
    flags = cpu_flags()
    if flags is not None:
        return any(f in flags for f in BF16_FLAGS)
    return _probe_bf16()


def check_precision(precision: str) -> None:
    """Refuse a precision this CPU does not compute natively (one line naming the fix)."""
    if precision not in PRECISIONS:
        raise BenchError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "bf16" and not native_bf16():
        raise BenchError(
            'precision = "bf16" needs a CPU with native bf16 (AMX or AVX-512 BF16); this one '
            'emulates it (~85x slower than fp32 on an AVX2 EPYC): set precision = "fp32"'
        )
