"""The paper's mathematics and the package's foundations: the plant models of Tables I/II, the PVPF
pole placement (eqs. 29-50), closed-loop analysis, discretization, the parameter files, the errors.
No rclpy, no matplotlib; imports nothing above it.
"""
