"""The recording process's resident memory over a run, kept in fixed memory for the end record:
a day-long record must not grow with its length, and this is how a run shows that it did not."""
from __future__ import annotations

import numpy as np
import psutil

SETTLE_S = 60.0          # growth is counted from the first sample at or after one minute


class MemoryTrace:
    """Resident set size against session time: one sample per `every_s`; when `capacity`
    samples are held every other one is dropped and the spacing doubles."""

    def __init__(self, every_s: float = 60.0, capacity: int = 256):
        self.every_s = every_s
        self.t_s = np.zeros(capacity)
        self.rss_b = np.zeros(capacity, np.int64)
        self.n = 0
        self.settled_b: int | None = None          # RSS at the first sample past SETTLE_S
        self.settled_t_s: float | None = None
        self.max_after_b = 0
        self._next_s = 0.0
        self._proc = psutil.Process()

    def maybe_sample(self, t_s: float) -> None:
        if t_s < self._next_s:
            return
        self._next_s = t_s + self.every_s
        rss = int(self._proc.memory_info().rss)
        if t_s >= SETTLE_S:
            if self.settled_b is None:
                self.settled_b, self.settled_t_s = rss, float(t_s)
            self.max_after_b = max(self.max_after_b, rss)
        if self.n == len(self.t_s):
            half = self.n // 2
            self.t_s[:half], self.rss_b[:half] = self.t_s[0:self.n:2], self.rss_b[0:self.n:2]
            self.n = half
            self.every_s *= 2.0
        self.t_s[self.n], self.rss_b[self.n] = t_s, rss
        self.n += 1

    def to_dict(self) -> dict:
        growth = (None if self.settled_b is None
                  else (self.max_after_b - self.settled_b) / 1e6)
        return {"t_s": [round(float(t), 1) for t in self.t_s[:self.n]],
                "rss_mb": [round(float(r) / 1e6, 2) for r in self.rss_b[:self.n]],
                "every_s": self.every_s, "settled_t_s": self.settled_t_s,
                "settled_rss_mb": None if self.settled_b is None else self.settled_b / 1e6,
                "max_rss_after_mb": self.max_after_b / 1e6 if self.settled_b else None,
                "growth_after_settle_mb": growth}
