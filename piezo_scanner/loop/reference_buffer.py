"""The controller side's reference buffer: the generator's blocks, ahead of the loop, the newest
block at or before each sample, the scan's last sample once known.
"""

from __future__ import annotations

import bisect

import numpy as np


class ReferenceBuffer:
    """Reference samples by absolute index, filled from blocks; later blocks override earlier
    ones."""

    def __init__(self):
        self._blocks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._starts: list[int] = []
        self.last_sample: int | None = None  # index of the final sample when the scan is finite

    def add(self, start: int, x, y, last: bool = False) -> None:
        x = np.asarray(x, float).tolist()  # Python floats: what get() hands out, at once
        y = np.asarray(y, float).tolist()
        if start not in self._blocks:
            self._starts.append(start)
            self._starts.sort()
        self._blocks[start] = (x, y)
        self._hit = None
        if last:
            self.last_sample = start + len(x) - 1

    # (start, end, x, y) of the block of the last lookup, while no block came since: the samples
    # start .. end - 1 are its own (up to its end, or to the start of a newer block within it)
    _hit = None

    def get(self, sample: int) -> tuple[float, float] | None:
        hit = self._hit
        if hit is None or not hit[0] <= sample < hit[1]:
            # the block that starts last at or before the sample (a later block overrides an
            # earlier one; blocks do not overlap in normal operation)
            i = bisect.bisect_right(self._starts, sample) - 1
            if i < 0:
                return None
            start = self._starts[i]
            x, y = self._blocks[start]
            end = start + len(x)
            if i + 1 < len(self._starts):
                end = min(end, self._starts[i + 1])
            if sample >= end:
                return None
            hit = self._hit = (start, end, x, y)
        i = sample - hit[0]
        return hit[2][i], hit[3][i]

    def drop_before(self, sample: int) -> None:
        keep = [s for s in self._starts if s + len(self._blocks[s][0]) > sample]
        for s in self._starts:
            if s not in keep:
                del self._blocks[s]
        self._starts = keep
        self._hit = None
