"""The recorder's check of a per-sample topic as it writes: which samples came, which came twice,
and which never came (the gaps it names in the file's ``piezo_scanner.recording`` metadata)."""

from __future__ import annotations

import struct

SAMPLE = struct.Struct("<Q")  # a DriveCommand's or Measurement's sample index, after the CDR header


class SampleCheck:
    """Continuity of a per-sample topic: new samples, duplicates (retransmissions), gaps. A sample
    that comes after later ones (a reliable writer's backlog delivered behind newer samples) fills
    its place in a gap, so the gaps are the samples that never came."""

    def __init__(self, sender: int = 0):
        self.next = 0
        self.duplicates = 0
        self.gaps: list[tuple[int, int]] = []
        # the loop's sender on the topic (senders.*): the only one whose samples are checked (a
        # rogue's would make the scan look recorded); None: any sender's
        self.sender = sender.to_bytes(8, "little") if sender else None

    def see_message(self, data: bytes) -> None:
        """``see`` the sample of a drive or measurement, when it is the loop sender's."""
        if self.sender is None or data[-8:] == self.sender:
            self.see(SAMPLE.unpack_from(data, 4)[0])

    def see(self, k: int) -> None:
        if k == self.next:
            self.next += 1
        elif k > self.next:
            self.gaps.append((self.next, k - 1))
            self.next = k + 1
        elif not self._fill(k):
            self.duplicates += 1

    def _fill(self, k: int) -> bool:
        """Take k out of the gap that holds it (the newest gaps first: a backlog fills the latest);
        False when no gap holds it (a copy of a sample already seen)."""
        gaps = self.gaps
        for i in range(len(gaps) - 1, -1, -1):
            a, b = gaps[i]
            if b < k:
                return False
            if a <= k:
                gaps[i : i + 1] = [g for g in ((a, k - 1), (k + 1, b)) if g[0] <= g[1]]
                return True
        return False
