"""Recordings: the CDR bytes of the per-sample messages, MCAP in the ROS 2 profile written and
read, recordings read back by sample index, their analysis. Imports core and instrument (rclpy only
to decode the optional message types).
"""
