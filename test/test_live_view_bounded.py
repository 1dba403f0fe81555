"""The live view's state over a long scan (a 256-line frame at 1 line/s is 12.85 M samples): its
reference blocks, the measurements waiting for theirs and the running RMS are bounded, and nothing
is kept per sample. The handlers alone, without a node or a server (their channels stubbed)."""

import collections
import tracemalloc

import numpy as np

from piezo_scanner.loop import wire
from piezo_scanner.loop.reference_wire import reference_block_cdr
from piezo_scanner.ros.live_view_node import MAX_BLOCKS, MAX_PENDING, LiveView, RunningRms
from piezo_scanner.ros.qos import SAMPLE_TOPICS

RATE, STEP, BLOCK, AHEAD = 20000.0, 20, 1000, 4  # the generator's blocks, 4 ahead of the loop


class _Channel:
    def __init__(self):
        self.messages = 0

    def has_sinks(self) -> bool:
        return True  # (every derived series computed and encoded)

    def log(self, message) -> None:
        self.messages += 1


def _live_view(window_n: int = 25) -> LiveView:
    lv = LiveView.__new__(LiveView)  # the handlers' state alone (no node, no server)
    lv.rate, lv.step, lv.params = RATE, STEP, {"rate_hz": RATE / STEP}
    lv.window_n, lv.rms = window_n, RunningRms(window_n)
    lv.blocks, lv.pending = {}, collections.deque(maxlen=MAX_PENDING)
    lv.topics = ["measurement", "reference"]
    lv.last_served = {t: -1 for t in SAMPLE_TOPICS}
    lv.served = {t: 0 for t in lv.topics}
    lv.channels = {t: _Channel() for t in lv.topics}
    lv.derived = {t: _Channel() for t in ("/live/tracking_error", "/live/xy", "/live/rms_error")}
    return lv


def _scan(lv: LiveView, n: int) -> None:
    """n samples of a scan: each reference block AHEAD blocks before the loop reaches it, and the
    served measurements (the others are dropped on their index alone)."""
    on_ref, on_meas = lv._handler("reference"), lv._handler("measurement")
    desired = np.linspace(-1e-6, 1e-6, BLOCK)
    for b in range(-(-n // BLOCK)):
        if b == 0:
            for a in range(AHEAD):
                on_ref(
                    reference_block_cdr(a * BLOCK, RATE, "none", False, desired, desired, desired)
                )
        nxt = (b + AHEAD) * BLOCK
        if nxt < n:
            on_ref(reference_block_cdr(nxt, RATE, "none", False, desired, desired, desired))
        for k in range(b * BLOCK, min(n, (b + 1) * BLOCK), STEP):
            on_meas(wire.pack_measurement(k, 0, 0, 0.0, 0.0, 1e-9 * (k % 7), 0.0))


def test_the_live_views_state_does_not_grow_with_the_scan():
    held = []
    for n in (100_000, 1_000_000):  # 5 s and 50 s of simulated time
        lv = _live_view()
        _scan(lv, 1000)  # imports and caches first
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]
            _scan(lv, n)
            held.append(tracemalloc.get_traced_memory()[0] - base)
        finally:
            tracemalloc.stop()
        assert len(lv.blocks) <= MAX_BLOCKS and len(lv.pending) == 0
        assert len(lv.rms.values) == lv.window_n
        assert lv.derived["/live/tracking_error"].messages == n // STEP + 1000 // STEP
    per_sample = (held[1] - held[0]) / 900_000
    print(f"live view: {held[0] / 1e3:.0f} kB held after 5 s, {held[1] / 1e3:.0f} kB after 50 s")
    assert per_sample < 0.01, per_sample  # bytes a sample


def test_measurements_without_their_reference_wait_in_a_bounded_queue():
    lv = _live_view()
    on_meas = lv._handler("measurement")
    for k in range(0, 40 * MAX_PENDING, STEP):  # no reference block ever comes
        on_meas(wire.pack_measurement(k, 0, 0, 0.0, 0.0, 0.0, 0.0))
    assert len(lv.pending) == MAX_PENDING
