"""The offline loop stepped by chunks: the lock-step sides of
:class:`piezo_scanner.loop.simulator.ClosedLoop` exchanging their messages sample by sample, the
rows handed on a chunk at a time (:func:`step_rows`)."""

from __future__ import annotations

import numpy as np


def step_rows(loop, n: int, ref_block, chunk: int | None = None):
    """Step ``loop`` (a :class:`~piezo_scanner.loop.simulator.ClosedLoop`) over n samples; yield
    (start, rows) ``chunk`` samples at a time (None: all n at once), in order, each as soon as it
    is complete: the rows of :meth:`ClosedLoop.step` (u_x, u_y, V_x-, V_y-, d_x, d_y), start
    counted from the loop's first sample here. ``ref_block(start, m)`` gives (r_x, r_y) of samples
    start .. start + m - 1 (counted likewise).

    The scan's last sample is known from the start; its references reach the controller's buffer
    loop.REF_BLOCK samples at a time, each block before the loop needs it. A sample a side refuses,
    and a lost measurement, are handled as :meth:`ClosedLoop.run` says; a sample the loop does not
    reach is a row of NaN."""
    chunk = max(1, n if chunk is None else int(chunk))
    k0 = loop._k
    refs = loop.ctrl.refs
    block = loop.REF_BLOCK
    fed = min(n, block)  # samples of r in the buffer so far
    rx, ry = ref_block(0, fed)
    refs.add(k0, rx, ry)
    refs.last_sample = k0 + n - 1  # (where the scan ends, whatever blocks are in)
    loop.plant.on_reference(k0, n, True)
    c0 = 0  # the chunk's first sample
    out = np.full((min(chunk, n), 6), np.nan)
    plant, on_drive, on_measurement = loop.plant, loop.plant.on_drive, loop.ctrl.on_measurement
    t = 0.0
    d = loop.ctrl.start(now=t) if k0 == 0 else loop.ctrl.resume(now=t)
    while not plant.finished:
        m = on_drive(*d, now=t) if d is not None else None
        if m is None:  # no drive, or one the plant refused: it drives zero after its timeout
            t += 1.01 * plant.timeout_s
            m = plant.on_timeout(now=t)
            if m is None:
                break
            d = (m[0], 0.0, 0.0)
        if plant.lost_last:  # lost on its way: the plant sends it again after retransmit_s
            t += 1.01 * plant.retransmit_s
            m = plant.poll(now=t)
        i = m[0] - k0
        while i - c0 >= len(out):  # the chunk is complete: hand it over
            yield c0, out
            c0 += len(out)
            out = np.full((min(chunk, n - c0), 6), np.nan)
        out[i - c0] = (d[1], d[2], m[1], m[2], m[3], m[4])
        if fed < n and i + 1 >= fed:  # the next drive's reference: the next block
            end = min(n, fed + block)
            rx, ry = ref_block(fed, end - fed)
            refs.add(k0 + fed, rx, ry)
            fed = end
        d = on_measurement(m[0], m[1], m[2], now=t, dx=m[3], dy=m[4])
    loop._k += n
    while c0 < n:  # the rest (NaN where the loop did not reach)
        yield c0, out
        c0 += len(out)
        out = np.full((min(chunk, n - c0), 6), np.nan)
