# Fitted by: calibrate_imu --data-dir ../shared/data/hw2_p2 --dataset 1 --dataset 2 --dataset 3
# accel_bias [counts], accel_sensitivity [mV/g, signed], gyro_bias [counts], gyro_sensitivity [mV/(rad/s)], body axis order x y z.
imu_replay_node:
  ros__parameters:
    accel_bias: [511.6214258603156, 500.52635704766453, 502.4852699432023]
    accel_sensitivity: [-335.50506396402636, -335.12105053492246, 331.82070112937345]
    gyro_bias: [373.5511957151624, 375.3335950857324, 369.6543304036322]
    gyro_sensitivity: [209.56900493569765, 201.51488312501587, 183.45644650912269]
