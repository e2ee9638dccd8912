# Parameters of node ukf_orientation_node for any MEMS IMU at any rate (the defaults of the
# parameter table, ukf_orientation_node/parameters.py). The course board's settings: penn_rig.yaml.
# Diagonals: orientation x y z then angular velocity x y z; or accelerometer x y z then gyroscope x y z.
ukf_orientation_node:
  ros__parameters:
    # initial covariance P0: orientation about the world x, y (tilt) and z (heading) axes, rad^2;
    # angular velocity (rad/s)^2. The start heading defines the world yaw, hence its tiny variance.
    initial_covariance: [0.05, 0.05, 1.0e-06, 0.1, 0.1, 0.1]
    # continuous-time process noise R (multiplied by dt): rad^2/s, (rad/s)^2/s
    process_noise: [1.0e-05, 1.0e-05, 1.0e-05, 10.0, 10.0, 10.0]
    # measurement noise densities: accelerometer (m/s^2)^2 s, gyroscope (rad/s)^2 s; a sample's
    # variance is density / dt, so the same values serve 50 Hz and 1 kHz
    measurement_noise: [0.1, 0.1, 0.1, 2.0e-05, 2.0e-05, 2.0e-05]
    gravity: 9.81
    mean_tolerance: 1.0e-06
    mean_max_iterations: 20
    accel_norm_gate: .inf
    accel_mahalanobis_gate: .inf
    # sensor-specific checks, off: set them from your IMU's datasheet (see penn_rig.yaml)
    frozen_gyro_samples: 0
    gyro_saturation: .inf
    startup_bias_seconds: 1.0
    static_gyro_threshold: 0.1
    static_accel_threshold: 0.5
    max_dt: 0.1
    # node only
    world_frame: world
    # message gates beyond any MEMS IMU's range (a corrupt message is dropped, never filtered)
    max_angular_rate: 100.0
    max_acceleration: 2000.0
