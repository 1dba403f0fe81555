"""The reference blocks of a generator that the chunked reader's first pass finds
(:mod:`piezo_scanner.recordings.stream_read`): their starts and lengths, not their samples."""

from __future__ import annotations

import array

import numpy as np

from piezo_scanner.recordings.sample_runs import SampleRuns


class ReferenceBlocks:
    """A generator's reference blocks (the first copy of each): by start, a row of their lengths;
    the non-finite desired samples of those that have any; whether each differs from the scan
    before each scan change (regimes.scan_changes), when there are changes. For the loop's
    generator, also the first sample each block counts for (the lowest start wins where blocks
    overlap) and whether the second pass took it."""

    __slots__ = ("rows", "lengths", "nonfinite", "differs", "effective", "taken")

    def __init__(self):
        self.rows: dict = {}  # start -> row
        self.lengths = array.array("Q")
        self.nonfinite: dict = {}  # row -> SampleRuns
        self.differs: list = []  # row -> (whether it differs, for each scan change)
        self.effective = array.array("Q")
        self.taken = bytearray()

    def __len__(self) -> int:
        return len(self.rows)

    def __contains__(self, start) -> bool:
        return start in self.rows

    def add(self, start: int, desired: np.ndarray, differs) -> None:
        row = self.rows[start] = len(self.lengths)
        self.lengths.append(len(desired))
        bad = np.flatnonzero(~np.isfinite(desired))
        if bad.size:
            self.nonfinite[row] = SampleRuns.of(bad.astype(np.uint64) + np.uint64(start))
        if differs is not None:
            self.differs.append(differs)
