"""System identification: excitations, FRFs, the fits of Tables I/II, identify from a recording.
No rclpy, no matplotlib; imports core, instrument and recordings.
"""
