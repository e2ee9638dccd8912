# Parameters of node ukf_orientation_node, also read by the batch mode (ukf_batch, estimate_rot).
# Diagonals: orientation x y z (body frame) then angular velocity x y z; or accel x y z then gyro x y z.
ukf_orientation_node:
  ros__parameters:
    # initial covariance P0: orientation about the world x, y (tilt) and z (heading) axes, rad^2;
    # angular velocity (rad/s)^2. The start heading defines the world yaw, hence its tiny variance.
    initial_covariance: [0.05, 0.05, 1.0e-06, 0.1, 0.1, 0.1]
    # continuous-time process noise R (multiplied by dt): rad^2/s, (rad/s)^2/s
    process_noise: [1.0e-05, 1.0e-05, 1.0e-05, 160.0, 160.0, 160.0]
    # measurement noise Q: accelerometer (m/s^2)^2, gyroscope (rad/s)^2
    measurement_noise: [10.0, 10.0, 10.0, 0.005, 0.005, 0.005]
    gravity: 9.81
    mean_tolerance: 1.0e-06
    mean_max_iterations: 20
    accel_norm_gate: 2.0
    accel_mahalanobis_gate: .inf
    frozen_gyro_samples: 10
    frozen_gyro_tolerance: 0.025
    frozen_accel_motion: 0.3
    frozen_gyro_pseudo_std: 0.6
    gyro_saturation: 5.5
    startup_bias_seconds: 1.0
    static_gyro_threshold: 0.1
    static_accel_threshold: 0.5
    max_dt: 0.1
    # node only
    world_frame: world
    qos_depth: 1000
    qos_reliability: reliable
    qos_history: keep_all
