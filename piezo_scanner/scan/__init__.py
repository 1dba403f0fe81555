"""The scan: what a scan is (``spec``), its reference and feed-forward (``reference``, ``paths``,
``raster``, ``excitation``), its parameters as the nodes take them (``params``), and the figures of
a scan (``metrics``, ``metrics_stream``). No rclpy."""
