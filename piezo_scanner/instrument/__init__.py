"""The emulated instrument and its scan: the two-axis tube, amplifiers, hysteresis, sensors, the
raster / feed-forward references, the lock-step loop sides, the offline simulator and the metrics.
No rclpy, no matplotlib; imports only core.
"""
