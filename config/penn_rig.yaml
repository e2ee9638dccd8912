# Rig profile: ukf_orientation_node on the course board (10-bit ADC IMU at ~100 Hz, hand-held, Vicon
# truth): what the demo, estimate_rot and the rig recipes load. Tuned by tools/tune.py (leave-one-out
# over datasets 1-3), before the accelerometer was decoupled from the heading (accel_decouple_heading); the
# re-tune after it was measured and not written: level on accuracy, an over-confident covariance
# (docs/accuracy.md). The generic defaults for any other IMU are ukf.yaml.
# Diagonals: orientation x y z (body frame) then angular velocity x y z; or accel x y z then gyro x y z.
ukf_orientation_node:
  ros__parameters:
    # initial covariance P0: orientation about the world x, y (tilt) and z (heading) axes, rad^2;
    # angular velocity (rad/s)^2. The start heading defines the world yaw, hence its tiny variance.
    initial_covariance: [0.029, 0.029, 5.8e-07, 0.058, 0.058, 0.058]
    # continuous-time process noise R (multiplied by dt): rad^2/s, (rad/s)^2/s
    process_noise: [2.32e-05, 2.32e-05, 2.32e-05, 1.45, 1.45, 1.45]
    # measurement noise densities: accelerometer (m/s^2)^2 s, gyroscope (rad/s)^2 s (a sample's
    # variance is density / dt: 10 (m/s^2)^2 and 1.6e-4 (rad/s)^2 at the rig's 100 Hz; with the
    # bias state the gyro is trusted for the rate and its bias is a state of its own)
    measurement_noise: [0.058, 0.058, 0.058, 9.063e-07, 9.063e-07, 9.063e-07]
    gravity: 9.81
    mean_tolerance: 1.0e-06
    mean_max_iterations: 20
    accel_norm_gate: .inf
    accel_mahalanobis_gate: .inf
    # the board's gyro sticks for 1-3 s at times (one ADC count of flicker around the same reading in every
    # log, about 0.29 rad/s) and clips at 5.75 rad/s; frozen while the board moves...
    frozen_gyro_samples: 10
    frozen_gyro_tolerance: 0.025
    frozen_accel_motion: 0.3
    frozen_gyro_pseudo_std: 0.4569
    # ...and while it rests (the stuck value is not the rest reading): a run of one count at a rate, longer
    # than any seen in motion on datasets 1-3 (at most 9 samples; frozen runs last 127-153)
    frozen_gyro_still_samples: 15
    gyro_saturation: 5.5
    startup_bias_seconds: 1.0
    static_gyro_threshold: 0.1
    static_accel_threshold: 0.5
    max_dt: 0.1
    # the estimator's extensions: the gyro-bias state and rest detection win on this board
    # (leave-one-out 2.73 / 2.74 deg, 3.06 / 3.25 before the accelerometer's decoupling, against 4.32 / 4.18
    # without; docs/accuracy.md); the
    # accelerometer low-pass does not (its gyro clips and freezes, so the inertial frame drifts)
    gyro_bias_estimation: true
    gyro_bias_noise: 5.8e-09
    initial_gyro_bias_std: 0.007616
    accel_lowpass_seconds: 0.0
    accel_lowpass_noise: 0.007656
    # (a low-pass in the estimate's frame did not help here either: benchmarks/estimator_round2.md)
    accel_lowpass_estimate_frame: false
    # the accelerometer corrects inclination only (gravity holds no heading; benchmarks/estimator_round2.md)
    accel_decouple_heading: true
    rest_seconds: 1.5
    rest_gyro_threshold: 0.035
    rest_accel_threshold: 0.5
    rest_rate_std: 0.007616
    smoother_noise_scale: 1.6
    # the board has no magnetometer; these are the generic values
    mag_heading_noise: 0.01148
    mag_norm_tolerance: 0.1
    mag_dip_tolerance: 0.175
    mag_heading_gate: 0.26
    mag_rejection_seconds: 60.0
    mag_reference_seconds: 20.0
    declination: 0.0
    mag_hard_iron: [0.0, 0.0, 0.0]
    mag_soft_iron: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    # estimator round two: off on this board (leave-one-out with simulated logs: none helps;
    # benchmarks/estimator_round2.md). Orientation process noise per (rad/s)^2 of gyro rate, s;
    # about the world vertical, rad^2/s; the smoother's accelerometer low-pass (0: raw) and its density
    rate_orientation_noise: 0.0
    heading_process_noise: 0.0
    smoother_accel_lowpass_seconds: 0.0
    smoother_accel_lowpass_noise: 0.1056
    # the 6-D smoother's zero-phase accelerometer (s; 0: off) and its density
    smoother_zero_phase_seconds: 0.0
    smoother_zero_phase_noise: 0.05280
    smoother_decouple_heading: true
    # input rules: the board's ranges (gyro about 11 rad/s, accelerometer about 50 m/s^2); its
    # stamps as they come, a restart after a jump
    max_angular_rate: 20.0
    max_acceleration: 80.0
    constant_dt: 0.0
    max_stamp_jump: 10.0
