# piezo_scanner scenario: a noisy 10 kHz sensor chain, the measurement 2 samples late.
# config/realistic.yaml (20 pm/sqrt(Hz), 10 kHz capacitive sensors) with the inject section below
# (docs/injection.md). `piezo-scanner run --config config/scenario_noisy_sensor.yaml`.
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
      type: pvpf                   # off | pvpf | ppf | irc (or `law`: a law's class, docs/laws.md)
      shift_rad_s: 2000.0          # rad/s
    coupling:
      # Cross-coupling of the two axes (our assumption: the paper shows the cross terms, Figs. 4-5
      # and 22-23, but gives no fits). Eccentric tube: mode axes turned from the electrode axes,
      # mode frequencies split, actuation not collocated with sensing (so G_yx != G_xy).
      enabled: true
      principal_axis_rad: 0.4      # rad, mode axes against the electrode axes
      mode_split: 0.005            # omega_{1,2}^2 = omega^2 (1 +- mode_split)
      skew_x_rad: 0.01             # rad, force direction of the x+ electrode off the x axis
      skew_y_rad: -0.005           # rad, force direction of the y+ electrode off the y axis
      actuation_skew: 0.1          # modes driven along m1 + eta m2, seen along m2 - eta m1: G_yx != G_xy
    sensor:
      # Capacitive sensors (ADE 4810): read the displacement (um, the unit of G_dv) and report m.
      gain: 1.0                    # calibration factor
      bandwidth_hz: 10000.0        # Hz, first-order
      noise_m_per_rtHz: 2.0e-11    # m/sqrt(Hz): 2 nm RMS per sample at 20 kHz
      seed: 0                      # noise seed (x uses seed, y uses seed + 1)
    voltage_amplifier:
      gain: 1.0                    # V/V: the command is the electrode voltage wanted
      rail_V: 200.0                # V, output limits +-rail_V
      bandwidth_hz: 0.0            # Hz, first-order; 0 = ideal
    hysteresis:
      # Hysteresis in the electrical domain: v_eff = v + H[v], v the electrode voltage
      # (piezo_scanner/hysteresis.py). form preisach: a Preisach model of relays that switch up at
      # alpha in (threshold_min_V, threshold_max_V] and down at any beta in [-alpha, alpha], density
      # s(alpha) K (1 - beta / threshold_max_V)^lens (s a parabola of peak preisach_gain over the band,
      # K normalizes the profile over [-threshold_max_V, threshold_max_V]), and their mirror images
      # (-beta, -alpha); it starts demagnetized. No relay switches while |v| stays below
      # threshold_min_V: H = 0 exactly. A loop bends all along its flanks (a lens, Fig. 18) and has
      # rounded tips without corner; the rising branch stays below the falling one at any amplitude,
      # and |H| stays below 9.2 V (the mass of half the density). Under PVPF the electrode sees about
      # 1.22 x the reference at 40 Hz (the loop's DC gain), so a 30 V reference (Figs. 14-17) keeps it
      # below 36.7 V: linear; a 32 V sine reference (Fig. 18) takes it to 39-40 V: a loop of about
      # 12 % of the range (d_x against the linear model's d_x).
      # form bump: Prandtl-Ishlinskii, `operators` play thresholds evenly spaced from threshold_min_V
      # up, r_j = r_0 + j (r_max - r_0) / n, weights that make the first-loading incremental gain
      # 1 + peak_gain sin(pi (v - r_0) / (r_max - r_0)) (a loop of parallel straight flanks; 2.5 gives
      # the same 12 % loop). form list: thresholds_V (V, > 0) and weights (one per threshold) as given.
      enabled: true
      form: preisach               # preisach | bump | list
      threshold_min_V: 37.0        # V, linear while |v| stays below it (smallest alpha / threshold)
      threshold_max_V: 42.0        # V, preisach: largest alpha; bump: the incremental gain is back to 1 above it
      preisach_gain: 3.1           # preisach: the peak of s (at 39.5 V), 0 to 100
      lens: 3                      # preisach: integer 0 (straight flanks) to 8: the wide relays weigh more
      operators: 50                # bump: number of play operators, 2 to 500
      peak_gain: 2.5               # bump: the largest extra incremental gain dv_eff/dv - 1 (at 39.5 V), 0 to 100
    inject:
      # a rig's imperfections on the plant (docs/injection.md); every key off by default
      seed: 1                      # seed of the injected noise
      noise_V_per_rtHz: 2.0e-5     # V/sqrt(Hz) on V_x-, V_y-: 2 mV RMS per sample at 20 kHz
      bandwidth_hz: 10000.0        # Hz, first-order lag of the measurement chain (V and d)
      delay_samples: 2             # samples: the measurement 100 us late at 20 kHz
      quantization_bits: 16        # d over sensor_range_m: an LSB of 0.31 nm
      sensor_range_m: 2.0e-5       # m, full range of the sensor (-10 um to +10 um)
