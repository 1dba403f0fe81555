# piezo_scanner: the tube under voltage drive (paper, Table I and Section V).
# ROS 2 parameter file: load with `--ros-args --params-file config/voltage.yaml`.
# "/**" gives every node of the graph the same values; nested keys become
# dotted parameter names (plant.G_vv.k1, ...).
/**:
  ros__parameters:
    drive: voltage                 # voltage | charge
    loop_rate_hz: 20000.0          # sampled loop rate, Hz (paper: dSPACE DS1103 at 20 kHz)
    plant:
      # G_vv(s) = k1 / (s^2 + two_zeta_omega s + omega_sq) + d1      eq. (5), V/V
      G_vv:
        k1: 1.6711e7               # V/V rad^2/s^2
        two_zeta_omega: 60.2       # rad/s
        omega_sq: 2.8488e7         # rad^2/s^2
        d1: -0.2723                # V/V, feed-through
      # G_dv(s) = (c1 s^2 + c2 s + c3) / (s^2 + two_zeta_omega s + omega_sq)   eq. (6), um/V
      G_dv:
        c1: 0.0055                 # um/V
        c2: -112.3                 # um/V rad/s
        c3: 1.807e6                # um/V rad^2/s^2
    controller:
      # PVPF pole placement, eqs. (29)-(50): the open-loop pole pair shifted left
      # by shift_rad_s, as a double pair (eq. 52).
      type: pvpf                   # off | pvpf | ppf
      shift_rad_s: 2000.0          # rad/s
