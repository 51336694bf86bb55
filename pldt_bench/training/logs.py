"""The run's logs: metrics.csv and evals.csv (append-only, cut back to the resumed step),
evals.jsonl (every evaluation in full) and optional TensorBoard events."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pldt_bench.evaluation.evaluator import EvalResult
from pldt_bench.io import atomic_write_text


class CsvLog:
    """An append-only CSV whose header is fixed by the first row; truncated on resume."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fields: list[str] | None = None

    def truncate(self, last_step: int) -> None:
        """Keep the rows of steps <= last_step (rows after the resumed checkpoint are redone)."""
        if not self.path.exists():
            return
        text = self.path.read_bytes().decode("utf-8", "replace").replace("\0", "")
        try:
            rows = list(csv.DictReader(io.StringIO(text)))
        except csv.Error:  # a corrupt log: rows after the checkpoint are redone anyway
            rows = []
        header = text.splitlines()[0].split(",") if text else None
        if header is not None and "step" not in header:
            header, rows = None, []  # not our header: start the log afresh
        keep = []
        for row in rows:
            try:
                if int(row["step"]) <= last_step and None not in row.values():
                    keep.append(row)
            except (TypeError, ValueError, KeyError):
                continue  # a half-written last line of an interrupted run
        out = io.StringIO()
        if header:
            w: csv.DictWriter[str] = csv.DictWriter(out, header)
            w.writeheader()
            w.writerows(keep)
            self.fields = header
        atomic_write_text(self.path, out.getvalue())

    def write(self, row: Mapping[str, Any]) -> None:
        new = not self.path.exists() or self.path.stat().st_size == 0
        if self.fields is None:
            self.fields = list(row)
        with open(self.path, "a", newline="", encoding="utf-8") as f:
            w: csv.DictWriter[str] = csv.DictWriter(f, self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


def open_tensorboard(run_dir: Path, enabled: bool) -> Any:
    """A SummaryWriter on ``run_dir/tb``, or None when off or tensorboard is not installed."""
    if not enabled:
        return None
    try:
        # Lazy: the tensorboard package is optional and slow to import.
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(run_dir / "tb"))


def log_eval(step: int, wall: float, r: EvalResult, log: CsvLog, run_dir: Path, tb: Any) -> None:
    """One evaluation into evals.csv, evals.jsonl and TensorBoard."""
    log.write({
        "step": step, "wall_time": round(wall, 3), "return_mean": r.mean, "return_std": r.std,
        "score_mean": "" if r.score is None else r.score,
        "score_std": "" if r.score_std is None else r.score_std,
        "length_mean": float(r.lengths.mean()),
        "returns": " ".join(repr(float(x)) for x in r.returns),
    })  # fmt: skip
    with open(run_dir / "evals.jsonl", "a", encoding="utf-8") as f:
        f.write(json.dumps({"step": step, **r.to_json()}) + "\n")
    if tb is not None:
        tb.add_scalar("eval/return", r.mean, step)
        if r.score is not None:
            tb.add_scalar("eval/score", r.score, step)


def logged_eval(path: Path, step: int) -> EvalResult | None:
    """The evaluation evals.jsonl holds for ``step``, if any."""
    if not path.exists():
        return None
    found = None
    for line in path.read_bytes().decode("utf-8", "replace").splitlines():
        try:
            data = json.loads(line)
            if data["step"] == step:
                found = EvalResult.from_json(data)
        except (ValueError, KeyError, TypeError, AttributeError):
            continue
    return found


def truncate_jsonl(path: Path, last_step: int) -> None:
    """Keep the evals.jsonl lines of steps <= last_step."""
    if not path.exists():
        return
    keep = []
    for line in path.read_bytes().decode("utf-8", "replace").splitlines():
        try:
            if json.loads(line)["step"] <= last_step:
                keep.append(line)
        except (ValueError, KeyError, TypeError):
            continue
    atomic_write_text(path, "".join(line + "\n" for line in keep))
