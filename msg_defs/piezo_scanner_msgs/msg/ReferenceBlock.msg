# A block of the reference for the sampled loop, published ahead of the loop by the raster generator.
# The controller adds its output to it: u[k] = z[k] + r[k] (eq. 12).

# Sample index of x[0] (count of samples since start, dimensionless).
uint64 start_sample
# Loop rate the block is sampled at (Hz).
float64 rate_hz
# Shaping of these samples: none | open-loop | closed-loop (eqs. 7, 54, 68).
string feedforward
# True when the scan ends after this block.
bool last
# Reference drive of the x+ electrode per sample: V in voltage drive, uC in charge drive.
float64[] x
# Reference drive of the y+ electrode per sample (the slow ramp): V or uC.
float64[] y
# Desired x displacement per sample (m): the triangle at the DC gain of the path driven.
float64[] desired_dx
# The generator's nonzero id, the same in every block it sends: the loop's nodes follow one generator
# and reject the blocks of any other (docs/protocol.md, senders). 0: a block without a sender.
uint64 sender_id
