# Measurement from the piezo tube scanner, one message per sample.

# Sample index (count of samples since start, dimensionless; matches DriveCommand.sample).
uint64 sample
# Simulated time of this sample (s, ns; simulation clock, not wall clock).
builtin_interfaces/Time stamp
# Voltage sensed on the x- electrode (V).
float64 v_x_minus
# Voltage sensed on the y- electrode (V).
float64 v_y_minus
# Displacement of the tube tip along x (m).
float64 d_x
# Displacement of the tube tip along y (m).
float64 d_y
# Random nonzero id the sending node draws at start (0: none); the receiver keeps to its peer's id
# and rejects the messages of any other sender (a second node, a rogue one). Last, so that every
# field keeps its natural CDR alignment and offset.
uint64 sender_id
