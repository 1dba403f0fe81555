# Status of one node of the emulated scanner, published at a low rate.

# Simulated time of the newest sample the node has handled (s, ns).
builtin_interfaces/Time stamp
# Name of the node that publishes this status.
string node
# running | waiting | fault | finished
string mode
# Newest sample index handled (dimensionless).
uint64 sample
# Whether the PVPF controller is in the loop (controller only; false elsewhere).
bool controller_enabled
# Sample at which the controller was last switched on or off (controller only).
uint64 controller_switch_sample
# Samples at which an amplifier reached its rails (plant only).
uint64 saturated_samples
# Messages rejected for a NaN or Inf payload.
uint64 rejected_nonfinite
# Messages rejected for a sample index already handled (retransmissions land here).
uint64 rejected_duplicate
# Messages rejected for a sample index ahead of the one expected.
uint64 rejected_index
# Times the plant waited longer than its timeout for a drive and drove zero instead.
uint64 timeouts
# Active faults, in words (empty when healthy).
string[] faults
# Simulated time over wall time since the previous status (dimensionless; 0 when unknown).
float64 real_time_factor
