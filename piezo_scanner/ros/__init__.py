"""The ROS 2 layer: QoS and parameters, the spin loop, CPU latency and pinning, one module per node,
and the runs of the graph. Nodes only move messages and parameters; the physics is below.
"""
