"""piezo_scanner: 2-axis piezo tube scanner simulation on ROS 2 Jazzy (placeholder; replaced by the package author)."""
