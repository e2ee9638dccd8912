# Fitted by: calibrate_imu --data-dir ../shared/data/hw2_p2 --dataset 1 --dataset 2 --dataset 3
# accel_bias [counts], accel_sensitivity [mV/g, signed], gyro_bias [counts], gyro_sensitivity [mV/(rad/s)], body axis order x y z.
imu_replay_node:
  ros__parameters:
    accel_bias: [511.73912698284295, 500.5454917017551, 502.5899990910305]
    accel_sensitivity: [-332.72535345411455, -335.36610433421913, 332.25059258200105]
    gyro_bias: [373.5494254216393, 375.4622210849571, 369.74796039801447]
    gyro_sensitivity: [196.7520804622343, 186.63130175390012, 175.96160076226835]
