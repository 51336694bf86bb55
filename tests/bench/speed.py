"""Speed targets: asserted where speed is what is being measured, reported elsewhere.

``python -m pytest tests/bench --benchmark-enable`` is a speed check: a missed target fails it.
The default run (the README's test command, CI) shares its cores with other work (±30% here,
and a ratio read 0.4999 beside two training runs against 0.69 on quiet cores), so there a missed
target is a warning with the figures: a timed assertion would fail on load, not on code. The
code under test still runs and its correctness checks still hold in both.
"""

from __future__ import annotations

import warnings
from typing import Any


class SpeedTargetMissed(UserWarning):
    """A speed target missed in a run without ``--benchmark-enable``."""


def check_target(benchmark: Any, met: bool, what: str) -> None:
    """Fail (benchmarks enabled) or warn (disabled) when ``met`` is False; ``what`` names the
    target and the measured figures."""
    if met:
        return
    if benchmark.disabled:
        warnings.warn(f"{what} (not asserted without --benchmark-enable)", SpeedTargetMissed,
                      stacklevel=2)  # fmt: skip
        return
    raise AssertionError(what)
