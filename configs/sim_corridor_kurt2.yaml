# Seed 004 test bed (depth visual gyroscope + UKF): KURT2 differential-drive base in a 61 m loop of
# orthogonal corridors, a forward-looking Kinect 0.45 m above the floor (5 Hz in the paper: read it
# every 0.2 s) and an IMU at 100 Hz; encoders at 100 Hz with 21950 ticks a wheel turn and slip.
name: sim_corridor_kurt2
description: "Seed 004 simulation: KURT2 with Kinect and IMU in a corridor loop"
clock: {type: sim}
simulation: {scene: corridor, seed: 4, physics_dt: 0.005}
devices:
  base:
    kind: wheeled_base
    backend: sim.kurt2
    params: {slip_mean: 0.01, slip_sigma: 0.01}
    watchdog_timeout_s: 0.2
  imu:
    kind: imu
    backend: sim.imu
    params: {rate_hz: 100}
    mount: {parent: base, transform: {translation: [0.0, 0.0, 0.15]}}
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 320, height: 240, noise: true}
    # camera z along the base x (forward), camera x = base -y (right), camera y = base -z (down)
    mount: {parent: base, transform: {translation: [0.10, 0.0, 0.45], rpy_deg: [-90, 0, -90]}}
