# Seed 004 over Zenoh, the device side: the simulated KURT2, its IMU and its Kinect in the corridor,
# served in real time by `depthservo serve configs/kurt2_navigator_served.yaml --activate`. The
# navigator runs in another process: configs/kurt2_navigator_remote.yaml.
name: kurt2_navigator_served
description: "Simulated KURT2 + IMU + Kinect in the corridor loop, served over Zenoh (seed 004)"
clock: {type: sim}
simulation: {scene: corridor, seed: 4, physics_dt: 0.01}
devices:
  base:
    kind: wheeled_base
    backend: sim.kurt2
    params: {slip_mean: 0.02, slip_sigma: 0.02, slip_correlation_s: 10.0, turn_slip: 0.15}
    watchdog_timeout_s: 0.5
  imu:
    kind: imu
    backend: sim.imu
    params: {rate_hz: 100}
    mount: {parent: base, transform: {translation: [0.0, 0.0, 0.15]}}
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 320, height: 240, noise: true, rate_hz: 5.0}
    mount: {parent: base, transform: {translation: [0.10, 0.0, 0.45], rpy_deg: [-90, 0, -90]}}
transport: {type: zenoh, namespace: kurt2, listen: ["tcp/127.0.0.1:7461"]}
