# Seed 004 over Zenoh, the navigator side: the paper's filter (DVG yaw + IMU + encoders + ICP)
# subscribing to the base, IMU and camera that configs/kurt2_navigator_served.yaml serves, and
# publishing the pose with its status on kurt2/ctl/navigator/status (info: x, y, yaw, sigmas).
#
#   depthservo serve configs/kurt2_navigator_served.yaml --activate     # one process
#   depthservo run configs/kurt2_navigator_remote.yaml --reference start.json   # another; start.json: {"x": 0, "y": 0, "yaw": 0}
#
# On the real robot: the same file with the devices' backends kurt2.can and xsens.mti and the
# Kinect driver (or those served by the robot's computer).
name: kurt2_navigator_remote
description: "The seed-004 navigator as a Zenoh service"
clock: {type: wall}
devices:
  base: {kind: wheeled_base, backend: zenoh.wheeled_base}
  imu: {kind: imu, backend: zenoh.imu}
  camera: {kind: depth_camera, backend: zenoh.depth_camera}
controller:
  type: navigator
  devices: {base: base, imu: imu, camera: camera}
  params:
    camera_mount: {translation: [0.10, 0.0, 0.45], rpy_deg: [-90, 0, -90]}
    law: {heading: vp, reference: imu, standstill_s: 2.0}
transport: {type: zenoh, namespace: kurt2, connect: ["tcp/127.0.0.1:7461"], listen: ["tcp/127.0.0.1:7462"]}
