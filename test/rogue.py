"""A rogue node for the sender tests: ``python test/rogue.py KIND [KIND ...]`` publishes, until
stopped, what the loop's nodes must never follow:

* ``reference``: ReferenceBlocks of another generator (3x the scan's amplitude, the block at 1000
  marked last, which would end the scan there), at 20 Hz, transient-local as the generator's;
* ``drive``: drives for sample 12 at 1 kHz, started before the loop (a plant that joined it would
  skip the loop's own samples 0 to 11);
* ``measurement``: plausible measurements of every sample at 2 kHz (a collector that took them
  would report their values);
* ``plausible``: drives of consecutive samples from 0 at 2 kHz, finite and within the rails (each
  costs the plant a take and a check);
* ``malformed``: drives of 40 bytes and big-endian drives, at 1 kHz (the reader counts them as
  malformed, the plant rejects them).

It prints ``rogue: publishing`` once its publishers exist.
"""

import sys
import time

import numpy as np
import rclpy
from rclpy.duration import Duration

from piezo_scanner.loop import wire
from piezo_scanner.ros.lifecycle import init_context
from piezo_scanner.ros.qos import REFERENCE_QOS, SAMPLE_QOS

ACK_EVERY = 20  # messages between two waits for every reader's acknowledgement


def main(kinds):
    from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock

    ctx = init_context([])
    node = rclpy.create_node("rogue", context=ctx)
    sender = wire.new_sender_id()
    pubs = {
        "reference": node.create_publisher(ReferenceBlock, "reference", REFERENCE_QOS),
        "drive": node.create_publisher(DriveCommand, "drive", SAMPLE_QOS),
        "measurement": node.create_publisher(Measurement, "measurement", SAMPLE_QOS),
    }
    topics = {"malformed": "drive", "plausible": "drive"}
    used = [pubs[t] for t in dict.fromkeys(topics.get(k, k) for k in kinds)]
    print("rogue: publishing", flush=True)
    k = 0
    t_ref = 0.0
    try:
        while True:
            now = time.monotonic()
            if "reference" in kinds and now - t_ref > 0.05:
                t_ref = now
                for start in (0, 1000, 2000):
                    msg = ReferenceBlock(
                        start_sample=start,
                        rate_hz=20000.0,
                        feedforward="none",
                        last=start == 1000,
                        sender_id=sender,
                    )
                    x = 90.0 * np.sin(np.arange(start, start + 1000) / 50.0)
                    msg.x = wire.float64_array(x)
                    msg.y = wire.float64_array(np.zeros(1000))
                    msg.desired_dx = wire.float64_array(np.full(1000, 1e-6))
                    pubs["reference"].publish(msg)
            if "drive" in kinds:
                pubs["drive"].publish(wire.pack_drive(12, 0, 600_000, 5.0, 0.0, sender))
            sec, ns = wire.stamp_of(k, 20000.0)
            if "measurement" in kinds:
                pubs["measurement"].publish(
                    wire.pack_measurement(k, sec, ns, 0.5, 0.0, 1e-6, 0.0, sender)
                )
            if "malformed" in kinds:
                good = wire.pack_drive(k, sec, ns, 5.0, 0.0, sender)
                pubs["drive"].publish(good[:40])
                pubs["drive"].publish(b"\x00\x00\x00\x00" + good[4:])  # CDR big-endian header
            if "plausible" in kinds:
                pubs["drive"].publish(wire.pack_drive(k, sec, ns, 5.0, 0.0, sender))
            k += 1
            if k % ACK_EVERY == 0:
                # as fast as the graph takes them, up to the rates above: a machine short of CPU
                # (other jobs beside the suite) throttles the rogue instead of queueing its
                # copies ahead of the loop's own messages without bound
                for pub in used:
                    pub.wait_for_all_acked(Duration(seconds=1.0))
            fast = "measurement" in kinds or "plausible" in kinds
            time.sleep(0.0005 if fast else 0.001)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        ctx.try_shutdown()


if __name__ == "__main__":
    main(sys.argv[1:])
