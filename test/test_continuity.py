"""The recorder's continuity check and `run`'s count of the samples a recording misses, on sample
sequences whose answer is known: in order, with gaps, with a backlog that comes behind newer
samples, with copies; and gaps of both topics over the same samples counted once."""

import random

from piezo_scanner.loop import wire
from piezo_scanner.recordings.completeness import missing_from_recording
from piezo_scanner.recordings.continuity import SampleCheck


def _runs(missing: set) -> list:
    """Sorted sample indices as (first, last) runs."""
    out = []
    for k in sorted(missing):
        if out and out[-1][1] + 1 == k:
            out[-1] = (out[-1][0], k)
        else:
            out.append((k, k))
    return out


def test_in_order_copies_and_a_gap():
    c = SampleCheck()
    for k in [0, 1, 2, 2, 3, 7, 8, 8, 9]:
        c.see(k)
    assert c.next == 10 and c.gaps == [(4, 6)] and c.duplicates == 2


def test_a_backlog_behind_newer_samples_fills_its_gap():
    """Samples 100..149 come after 150..199 (a writer's backlog delivered late): no gap remains,
    and none of them counts as a copy."""
    c = SampleCheck()
    for k in [*range(100), *range(150, 200), *range(100, 150)]:
        c.see(k)
    assert c.gaps == [] and c.duplicates == 0 and c.next == 200


def test_random_arrivals_leave_exactly_the_samples_that_never_came():
    rng = random.Random(7)
    n = 5000
    never = set(rng.sample(range(n - 1), 300))  # (the last sample comes: next is n)
    order = [k for k in range(n) if k not in never]
    # local shuffles (a backlog delivered behind newer samples), and a copy of every tenth sample
    for i in range(0, len(order) - 50, 97):
        block = order[i : i + 50]
        rng.shuffle(block)
        order[i : i + 50] = block
    order += [order[i] for i in range(0, len(order), 10)]
    c = SampleCheck()
    for k in order:
        c.see(k)
    assert c.gaps == _runs(never)
    assert c.duplicates == len(range(0, n - len(never), 10))


def test_only_the_loop_senders_samples_are_checked():
    c = SampleCheck(sender=0x1234)
    for k, sender in [(0, 0x1234), (1, 0x9999), (5, 0x9999), (1, 0x1234)]:
        c.see_message(wire.pack_drive(k, 0, 0, 0.0, 0.0, sender))
    assert c.next == 2 and c.gaps == [] and c.duplicates == 0


def test_missing_counts_each_sample_once_and_leaves_the_loops_own_gaps_out():
    # drive and measurement both miss 100..199; drive alone also misses 300..309; the loop sent no
    # measurement for 150..159 (a node gone): those are not the recording's loss
    gaps = {"drive": [(100, 199), (300, 309)], "measurement": [(100, 199)], "reference": [(0, 9)]}
    loop_gaps = {"measurement": [[150, 159]], "drive": [[150, 159]]}
    assert missing_from_recording(gaps, loop_gaps) == 90 + 10
    assert missing_from_recording(gaps, {}) == 110
    assert missing_from_recording({"drive": [(5, 5)], "measurement": [(4, 6)]}, {}) == 3
    assert missing_from_recording({}, loop_gaps) == 0
