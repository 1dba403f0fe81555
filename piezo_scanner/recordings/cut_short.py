"""The files a run cut short leaves: a recording with no complete chunk holds nothing to read, and
is removed rather than left as a file that no reader opens.
"""

from __future__ import annotations

import json
import os

from piezo_scanner.recordings.mcap_reader import iter_raw


def remove_cut_short(paths: list[str], since: float) -> list[str]:
    """After a failed write (a full disk): remove the files of ``paths`` (and the temporary
    ``.part.npz`` of an .npz; in a directory of ``paths``, its files written after ``since``, s
    since the epoch) that were left cut short: an .mcap that reads no message, a .png
    without its IEND chunk, an .npz or .json that does not parse, an empty file. The files removed.
    """

    removed = []
    for path in paths:
        files = [path, path + ".part.npz"]
        if os.path.isdir(path):
            files = [e.path for e in os.scandir(path) if e.is_file()]
        for p in files:
            if not os.path.isfile(p) or os.path.getmtime(p) < since - 1.0:
                continue  # not written by this command
            ext = os.path.splitext(p)[1].lower()
            try:
                with open(p, "rb") as fh:
                    size = os.fstat(fh.fileno()).st_size
                    fh.seek(max(0, size - 12))
                    tail = fh.read()
                if p.endswith(".part.npz") or size == 0:
                    cut = True
                elif ext == ".mcap":  # kept when it reads up to a complete chunk, as a killed run's
                    cut = not tail.endswith(b"\x89MCAP0\r\n") and not reads_a_chunk(p)
                elif ext == ".png":
                    cut = not tail.endswith(b"IEND\xaeB`\x82")
                elif ext == ".json":
                    with open(p, encoding="utf-8") as fh:
                        json.load(fh)
                    cut = False
                elif ext == ".npz":
                    import zipfile

                    cut = zipfile.ZipFile(p).testzip() is not None
                else:
                    cut = False
            except Exception:  # noqa: BLE001 - unreadable: cut short
                cut = True
            if cut:
                try:
                    os.unlink(p)
                    removed.append(p)
                except OSError:
                    pass
    return removed


def reads_a_chunk(path: str) -> bool:
    """Whether the MCAP file ``path``, cut short, still reads a message (recover=True)."""

    try:
        return next(iter(iter_raw(path, recover=True)), None) is not None
    except Exception:  # noqa: BLE001 - nothing readable
        return False
