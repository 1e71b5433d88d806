# Seed 004 (Chen, Chai & Roth, "A single frame depth visual gyroscope and its integration for robot
# navigation and mapping in structured indoor environments", J. Intell. Robot. Syst. 2015): KURT2
# once around the 61 m loop of orthogonal corridors (18.5 m x 12 m centreline), Kinect at 5 Hz
# (0.8-4 m, missing data), Xsens-like IMU and encoders at 100 Hz with gyro bias drift and wheel
# slip. The paper's filter (DVG yaw + IMU + encoders + ICP, 8-state UKF) and its baselines watch the
# same drive; about 937 depth frames, as in the paper.
#
#   depthservo run configs/kurt2_corridor_navigation.yaml --out out/navigation
#   depthservo run configs/kurt2_corridor_navigation.yaml --resolution 160x120 --max-distance-m 20
#
# The same navigator served over Zenoh: configs/kurt2_navigator_served.yaml (devices) and
# configs/kurt2_navigator_remote.yaml (navigator).
name: kurt2_corridor_navigation
description: "KURT2 around the 61 m corridor loop: DVG + IMU + encoders + ICP in the paper's UKF (seed 004)"
clock: {type: sim}
simulation: {scene: corridor, seed: 4, physics_dt: 0.01}
devices:
  base:
    kind: wheeled_base
    backend: sim.kurt2
    # skid steering: 2 % +- 2 % slip varying along the floor (10 s correlation), 15 % more on the spot
    params: {slip_mean: 0.02, slip_sigma: 0.02, slip_correlation_s: 10.0, turn_slip: 0.15}
    watchdog_timeout_s: 0.2
  imu:
    kind: imu
    backend: sim.imu
    params: {rate_hz: 100}
    mount: {parent: base, transform: {translation: [0.0, 0.0, 0.15]}}
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 320, height: 240, noise: true, rate_hz: 5.0}
    # camera z along the base x (forward), camera x = base -y (right), camera y = base -z (down)
    mount: {parent: base, transform: {translation: [0.10, 0.0, 0.45], rpy_deg: [-90, 0, -90]}}
controller:
  type: navigator
  devices: {base: base, imu: imu, camera: camera}
  params:
    camera_mount: {translation: [0.10, 0.0, 0.45], rpy_deg: [-90, 0, -90]}
    law:
      heading: vp          # the paper's vanishing-point DVG
      reference: imu       # the +-pi/2 reference change on sharp turns, detected by the IMU
      standstill_s: 2.0    # gyro bias measured at rest before the drive
experiment:
  type: navigation
  params:
    speed_m_s: 0.41
    turn_rate_rad_s: 0.4
