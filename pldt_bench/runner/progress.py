"""The runner's progress display: overall (runs done / total, ETA) and per running run.

Fed with the event tuples of :mod:`pldt_bench.runner.execute`. The ETA counts a running run
as the fraction of its updates done, so a suite of very unequal runs still gets a sensible
estimate once a few runs have moved; it extrapolates this session's rate only (runs already
complete before the session do not make it look faster).
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO


def fmt_seconds(s: float | None) -> str:
    """'1h02m', '3m05s', '12s' ('?' when unknown)."""
    if s is None or s != s or s == float("inf"):
        return "?"
    s = round(s)
    if s >= 3600:
        return f"{s // 3600}h{(s % 3600) // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class Board:
    """Overall bar + the running runs, drawn with tqdm on a terminal, as lines otherwise."""

    def __init__(
        self, total: int, already_done: int, *, enabled: bool = True, stream: TextIO | None = None,
        line_every_s: float = 30.0,
    ) -> None:  # fmt: skip
        self.total, self.done, self.failed = total, already_done, 0
        self.start_done = already_done
        self.running: dict[str, tuple[int, int]] = {}  # key -> (step, steps)
        self.scores: dict[str, float] = {}
        self.t0 = time.perf_counter()
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.line_every_s, self._last_line = line_every_s, 0.0
        self.bar: Any = None
        if enabled and self.tty:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=total, initial=already_done, file=self.stream, dynamic_ncols=True,
                bar_format="runs {percentage:3.0f}%|{bar:20}| {desc}",
            )  # fmt: skip
        self._show()

    @property
    def progress(self) -> float:
        """Runs done, counting running runs by their fraction of updates."""
        return self.done + sum(s / max(n, 1) for s, n in self.running.values())

    def eta(self) -> float | None:
        moved = self.progress - self.start_done
        if moved <= 1e-6:
            return None
        elapsed = time.perf_counter() - self.t0
        return elapsed * (self.total - self.progress) / moved

    def status(self) -> str:
        """'3/30 runs | ETA 1h02m | dt/hopper-medium/seed0 1200/2500 | ...'."""
        parts = [f"{self.done}/{self.total} runs", f"ETA {fmt_seconds(self.eta())}"]
        if self.failed:
            parts.append(f"{self.failed} failed")
        for key, (s, n) in list(self.running.items())[:4]:
            parts.append(f"{key} {s}/{n}")
        return " | ".join(parts)

    def _show(self, force: bool = False) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.set_description_str(self.status(), refresh=False)
            self.bar.n = round(self.progress, 3)
            self.bar.refresh()
            return
        t = time.perf_counter()
        if force or t - self._last_line >= self.line_every_s:
            self._last_line = t
            print(f"[{fmt_seconds(t - self.t0)}] {self.status()}", file=self.stream, flush=True)

    def write(self, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def handle(self, event: tuple[Any, ...]) -> None:
        kind, key = event[0], event[1]
        if kind == "start":
            self.running[key] = (0, int(event[2]))
        elif kind == "step":
            self.running[key] = (int(event[2]), int(event[3]))
        elif kind == "eval":
            if event[3] is not None:
                self.scores[key] = float(event[3])
            s, n = self.running.get(key, (0, 1))
            self.running[key] = (max(s, int(event[2])), n)
        elif kind == "end":
            self.running.pop(key, None)
            status, secs = event[2], float(event[3])
            if status == "failed":
                self.failed += 1
            else:
                self.done += 1
                score = self.scores.get(key)
                tail = "" if score is None else f", last score {score:.1f}"
                self.write(f"done {key} in {fmt_seconds(secs)}{tail}")
            self._show(force=True)
            return
        self._show()

    def close(self) -> None:
        if self.bar is not None:
            self._show()
            self.bar.close()
