"""The lock-step loop: the plant's and the controller's sides (``lockstep``), the contract a
controller keeps (``conformance``), the physical limits of a drive (``drive_limits``), the wire
format of the per-sample messages (``wire``, ``reference_wire``), the offline simulator that steps
the same sides (``simulator``), and a run's record (``run_record``). No rclpy."""
