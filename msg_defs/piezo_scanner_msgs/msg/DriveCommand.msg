# Drive command for the two driven electrodes (x+ and y+) of the piezo tube.
# One message per sample of the simulated control loop.

# Sample index (count of samples since start, dimensionless).
uint64 sample
# Simulated time of this sample (s, ns; simulation clock, not wall clock).
builtin_interfaces/Time stamp
# Drive of the x+ electrode: V in voltage drive, uC (the charge unit of Table II) in charge drive.
float64 x_plus
# Drive of the y+ electrode: V in voltage drive, uC (the charge unit of Table II) in charge drive.
float64 y_plus
# Random nonzero id the sending node draws at start (0: none); the receiver keeps to its peer's id
# and rejects the messages of any other sender (a second node, a rogue one). Last, so that every
# field keeps its natural CDR alignment and offset.
uint64 sender_id
