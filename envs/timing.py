"""Wall-clock timing of named stages: the one helper behind every recorded `timings` dict.

An episode or an evaluation records how long each of its stages took (seconds, wall clock) in a
plain dict (`EpisodeRecord.timings`, the evaluation's phase times, a trial's "render_s"):

    timer = StageTimer(record.timings)
    with timer("render"):
        obs = observe(...)          # record.timings["render"] = its wall time

A stage that raises records nothing (as the hand-placed pairs it replaces did). `Stopwatch` is the
same clock for a duration that is read rather than stored under a key (a per-trial share, an
episode's total). `StageTotals` sums the wall and CPU time of a stage that runs many times (the
executor's IK and physics steps).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator


class Stopwatch:
    """Wall time since construction (`time.perf_counter`), in seconds."""

    def __init__(self) -> None:
        self._t0 = time.perf_counter()

    def elapsed(self) -> float:
        """Seconds since the stopwatch was made."""
        return time.perf_counter() - self._t0


class StageTimer:
    """Records the wall time of named stages into a dict.

    Attributes:
      timings: {stage name: seconds}, the dict given (filled in place) or a new one.
    """

    def __init__(self, timings: dict | None = None) -> None:
        self.timings = {} if timings is None else timings

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        """Times the `with` block as stage `name` (stored when the block completes)."""
        watch = Stopwatch()
        yield
        self.timings[name] = watch.elapsed()


class StageTotals:
    """Wall and CPU (`time.process_time`) seconds summed over the repeats of named stages.

    Attributes:
      wall: {stage name: seconds}; cpu: {stage name: CPU seconds of this process}.
    """

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        """Adds the `with` block's wall and CPU time to stage `name`."""
        t0, c0 = time.perf_counter(), time.process_time()
        yield
        self.wall[name] = self.wall.get(name, 0.0) + time.perf_counter() - t0
        self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - c0
