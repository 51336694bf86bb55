"""The precision guard: bf16 is refused, before any work, on a CPU that lacks native bf16, and
accepted where it has it; detection reads the CPU flags (issue 17 §3)."""

from __future__ import annotations

import pytest

from pldt_bench import precision
from pldt_bench.algos.base import TaskInfo, config_from_mapping
from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.gdt import GDTConfig
from pldt_bench.algos.pldt import PLDTConfig
from pldt_bench.algos.transformer import autocast
from pldt_bench.errors import BenchError


@pytest.fixture
def cpu(monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    """Set which kind of CPU the guard sees: cpu(True) native bf16, cpu(False) not."""

    def set_native(native: bool) -> None:
        precision.native_bf16.cache_clear()
        monkeypatch.setenv("PLDT_BENCH_NATIVE_BF16", "1" if native else "0")

    yield set_native
    precision.native_bf16.cache_clear()


@pytest.mark.parametrize("cls", [DTConfig, PLDTConfig, GDTConfig])
def test_bf16_refused_without_native_bf16(cpu, cls) -> None:  # type: ignore[no-untyped-def]
    cpu(False)
    with pytest.raises(BenchError, match='set precision = "fp32"') as err:
        cls(precision="bf16")
    assert "\n" not in str(err.value)
    with pytest.raises(BenchError, match="native bf16"):
        config_from_mapping(cls, {"precision": "bf16"}, "agents/dt.toml")
    with pytest.raises(BenchError, match="native bf16"):
        autocast("bf16")  # the one autocast helper refuses it too
    cls(precision="fp32")  # fp32 is never refused


def test_bf16_accepted_with_native_bf16(cpu) -> None:  # type: ignore[no-untyped-def]
    cpu(True)
    cfg = DTConfig(precision="bf16", n_layer=1, n_embd=16, context=2)
    DT(TaskInfo("t", (3,), 2, False, 10, 1.0, (1.0,)), cfg, 0)
    assert autocast("bf16").fast_dtype.is_floating_point


def test_unknown_precision_is_refused(cpu) -> None:  # type: ignore[no-untyped-def]
    cpu(True)
    with pytest.raises(BenchError, match="precision must be one of"):
        DTConfig(precision="fp16")


def test_detection_reads_the_cpu_flags(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.delenv("PLDT_BENCH_NATIVE_BF16", raising=False)
    amd = tmp_path / "amd"
    amd.write_text("processor\t: 0\nflags\t\t: fpu sse avx2 fma\n")
    intel = tmp_path / "intel"
    intel.write_text("processor\t: 0\nflags\t\t: fpu avx512f avx512_bf16 amx_bf16 amx_tile\n")
    read = precision.cpu_flags
    for path, native in ((amd, False), (intel, True)):
        flags = read(path)
        assert flags is not None
        monkeypatch.setattr(precision, "cpu_flags", lambda flags=flags: flags)
        precision.native_bf16.cache_clear()
        assert precision.native_bf16() is native
    assert read(tmp_path / "missing") is None
    precision.native_bf16.cache_clear()


def test_defaults_never_pick_bf16() -> None:
    assert DTConfig().precision == PLDTConfig().precision == GDTConfig().precision == "fp32"
