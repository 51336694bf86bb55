"""The speed-target rule itself (speed.py): a miss fails a benchmark run and warns elsewhere."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from speed import SpeedTargetMissed, check_target


def test_a_missed_target_fails_with_benchmarks_enabled() -> None:
    with pytest.raises(AssertionError, match=r"ratio 0\.40"):
        check_target(SimpleNamespace(disabled=False), False, "ratio 0.40 < 0.5")


def test_a_missed_target_warns_with_benchmarks_disabled() -> None:
    with pytest.warns(SpeedTargetMissed, match=r"ratio 0\.40 < 0\.5 \(not asserted"):
        check_target(SimpleNamespace(disabled=True), False, "ratio 0.40 < 0.5")


def test_a_met_target_is_silent() -> None:
    for disabled in (False, True):
        check_target(SimpleNamespace(disabled=disabled), True, "unused")
