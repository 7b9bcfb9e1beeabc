"""Progress of a run in work units (one training epoch is one unit), reported as a fraction, and the
cancellation poll between steps and epochs."""

from __future__ import annotations

import time
from collections.abc import Callable

from curator.score import Cancelled


class Progress:
    def __init__(self, total_units: float, on_progress: Callable[[float, str], None] | None = None,
                 should_cancel: Callable[[], bool] | None = None):
        self.total_units, self.units = total_units, 0.0
        self.on_progress, self.should_cancel = on_progress, should_cancel
        self.t0 = time.perf_counter()

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t0

    def advance(self, units: float, msg: str) -> None:
        """``units`` more are done (a resumed step advances by what it skipped)."""
        self.units = min(self.units + units, self.total_units)
        if self.on_progress is not None:
            self.on_progress(min(self.units / self.total_units, 1.0), msg)

    def check_cancel(self, where: str) -> None:
        if self.should_cancel is not None and self.should_cancel():
            raise Cancelled(f"experiment cancelled {where}")
