"""piezo_scanner: an emulated piezoelectric tube scanner (Bhikkaji, Ratnam, Fleming, Moheimani, IEEE TCST 2007).

The pure core (plant models, PVPF design, closed-loop analysis, discretization, and later the
instrument and signal generation) never imports rclpy; the ROS 2 nodes are thin wrappers.
"""

__version__ = "0.1.0"
