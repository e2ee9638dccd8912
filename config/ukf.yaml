# Parameters of node ukf_orientation_node for any MEMS IMU at any rate (the defaults of the
# parameter table, ukf_orientation_node/core/parameters.py; every row: docs/nodes.md).
# The course board's settings: penn_rig.yaml.
# Diagonals: orientation x y z then angular velocity x y z; or accelerometer x y z then gyroscope x y z.
ukf_orientation_node:
  ros__parameters:
    # initial covariance P0: orientation about the world x, y (tilt) and z (heading) axes, rad^2;
    # angular velocity (rad/s)^2. The start heading defines the world yaw, hence its tiny variance.
    initial_covariance: [0.01479, 0.01479, 2.958e-07, 0.02958, 0.02958, 0.02958]
    # continuous-time process noise R (multiplied by dt): rad^2/s, (rad/s)^2/s
    process_noise: [2.367e-05, 2.367e-05, 2.367e-05, 2.958, 2.958, 2.958]
    # measurement noise densities: accelerometer (m/s^2)^2 s, gyroscope (rad/s)^2 s; a sample's
    # variance is density / dt, so the same values serve 50 Hz and 1 kHz
    measurement_noise: [0.1479, 0.1479, 0.1479, 2.367e-06, 2.367e-06, 2.367e-06]
    gravity: 9.81
    mean_tolerance: 1.0e-06
    mean_max_iterations: 20
    accel_norm_gate: .inf
    accel_mahalanobis_gate: .inf
    # sensor-specific checks, off: set them from your IMU's datasheet (see penn_rig.yaml)
    frozen_gyro_samples: 0
    frozen_gyro_pseudo_std: 0.1633
    gyro_saturation: .inf
    startup_bias_seconds: 1.0
    static_gyro_threshold: 0.1
    static_accel_threshold: 0.5
    max_dt: 0.1
    # the estimator's extensions (docs/estimator.md); FilterConfig.appendix() is the seed's plain UKF
    gyro_bias_estimation: true
    gyro_bias_noise: 2.958e-09
    initial_gyro_bias_std: 0.005436
    # the accelerometer low-passed in an almost inertial frame (VQF): time constant s, its noise density
    accel_lowpass_seconds: 2.0
    accel_lowpass_noise: 0.01183
    # 6-D: that low-pass in the world frame of the filter's own estimate (held to gravity by the filter)
    # instead of VQF's gyro-integrated frame (which drifts with the gyro's scale errors)
    accel_lowpass_estimate_frame: true
    # the accelerometer corrects inclination only, in 6-D too (gravity holds no heading)
    accel_decouple_heading: true
    # rest: quiet for rest_seconds -> zero-rate pseudo measurement (pins the bias)
    rest_seconds: 1.5
    rest_gyro_threshold: 0.035
    rest_accel_threshold: 0.5
    rest_rate_std: 0.005436
    # the RTS smoother (batch only) runs with every noise variance times this: the smoothed
    # covariance's level (tools/tune.py step 3)
    smoother_noise_scale: 0.58
    # magnetometer (node: use_mag true; batch: --mag): heading relative to magnetic north
    mag_heading_noise: 0.008874
    mag_norm_tolerance: 0.1
    mag_dip_tolerance: 0.175
    mag_heading_gate: 0.26
    mag_rejection_seconds: 60.0
    mag_reference_seconds: 20.0
    declination: 0.0
    # hard/soft iron from calibrate_mag (tesla; row-major 3 x 3)
    mag_hard_iron: [0.0, 0.0, 0.0]
    mag_soft_iron: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    # estimator round two (benchmarks/estimator_round2.md: chosen on BROAD folds by motion type)
    # orientation process noise per (rad/s)^2 of gyro rate, s; about the world vertical, rad^2/s
    rate_orientation_noise: 2.241e-06
    heading_process_noise: 0.0
    # the smoother (batch only): its forward pass's accelerometer low-pass (s; 0: raw accelerometer)
    # and that low-pass's noise density, (m/s^2)^2 s; its 9-D gain split about the world vertical
    smoother_accel_lowpass_seconds: 0.5
    smoother_accel_lowpass_noise: 0.04733
    # 6-D: instead, the accelerometer low-passed forward and backward (zero phase, s; 0: off) in the
    # world frame of the online estimate, and its noise density, (m/s^2)^2 s
    smoother_zero_phase_seconds: 1.0
    smoother_zero_phase_noise: 0.02367
    smoother_decouple_heading: true
    # input rules (node and batch alike): gates beyond any MEMS IMU's range (a corrupt message is
    # dropped, never filtered); the stamps as they come (constant_dt 0), a restart after a jump
    max_angular_rate: 100.0
    max_acceleration: 2000.0
    constant_dt: 0.0
    max_stamp_jump: 10.0
    # node only: the outputs' world convention (REP 103) and frame (REP 105), live QoS
    use_mag: false
    mag_max_age: 0.1
    world_frame: enu
    fixed_frame: odom
    publish_tf: false
    qos_history: keep_last
    qos_depth: 100
