# piezo_scanner: the tube under charge drive (paper, Table II and Section VI).
# ROS 2 parameter file: load with `--ros-args --params-file config/charge.yaml`.
/**:
  ros__parameters:
    drive: charge                  # voltage | charge
    loop_rate_hz: 20000.0          # sampled loop rate, Hz
    plant:
      # G_qq(s) = k1 / (s^2 + two_zeta_omega s + omega_sq) + d1      eq. (63), V per charge unit
      G_qq:
        k1: 4.8753e6
        two_zeta_omega: 78.9826    # rad/s
        omega_sq: 2.9426e7         # rad^2/s^2
        d1: -0.078                 # feed-through
      # G_dq(s) = (c1 s^2 + c2 s + c3) / (s^2 + two_zeta_omega s + omega_sq)   eq. (64)
      G_dq:
        c1: 0.0015
        c2: 0.1185
        c3: 5.874e5
    controller:
      type: pvpf                   # off | pvpf | ppf
      shift_rad_s: 2000.0          # rad/s, eq. (66)
