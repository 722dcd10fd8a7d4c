"""The benchmarks' host CPU meter (bench/benchlib.py): the steal and idle shares it reports."""

import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from benchlib import HostCpuMeter


def test_shares_are_of_all_cpu_time_over_the_interval(monkeypatch: pytest.MonkeyPatch) -> None:
    # user nice system idle iowait irq softirq steal
    reads = iter([[100, 0, 50, 400, 0, 0, 0, 10], [400, 0, 150, 500, 0, 0, 0, 110]])
    monkeypatch.setattr(HostCpuMeter, "_read", staticmethod(lambda: next(reads)))
    meter = HostCpuMeter()
    # deltas: user 300, system 100, idle 100, steal 100 of 600
    assert meter.percentages() == {"host_steal_percent": 16.7, "host_idle_percent": 16.7}


def test_no_proc_stat_gives_no_shares(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(HostCpuMeter, "_read", staticmethod(lambda: None))
    assert HostCpuMeter().percentages() == {}


@pytest.mark.skipif(not Path("/proc/stat").exists(), reason="Linux /proc/stat only")
def test_this_host_reads_shares_between_0_and_100() -> None:
    meter = HostCpuMeter()
    end = time.monotonic() + 0.3  # ~30 clock ticks per CPU
    while time.monotonic() < end:
        pass
    shares = meter.percentages()
    assert set(shares) == {"host_steal_percent", "host_idle_percent"}
    assert all(0.0 <= v <= 100.0 for v in shares.values())
