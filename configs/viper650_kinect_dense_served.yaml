# Seed 000 split over Zenoh, device side: the simulated Viper 650 + Kinect of
# configs/viper650_kinect_dense.yaml, served by `depthservo serve` (which runs the simulation in
# real time). The controller side is configs/viper650_kinect_dense_remote.yaml.
#   depthservo serve configs/viper650_kinect_dense_served.yaml
name: viper650_kinect_dense_served
description: "Seed 000 devices (simulated Viper 650 + Kinect) served over Zenoh"
clock: {type: sim}
simulation: {scene: tabletop, seed: 0}
devices:
  arm: {kind: arm, backend: sim.viper650, watchdog_timeout_s: 0.1}
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 320, height: 240, noise: true}
    mount: {parent: arm, transform: {translation: [0.0, 0.0, 0.05], rpy_deg: [0, 0, 0]}}
transport:
  type: zenoh
  namespace: depthservo/viper650
  listen: [tcp/127.0.0.1:7447]        # another machine: tcp/0.0.0.0:7447 (see docs/zenoh_transport.md)
  # Authentication, command access and signed data (docs/security.md):
  # auth: {user: device, password: "...", dictionary_file: /etc/depthservo/zenoh_users.txt}
  # access_control: {command_publishers: [controller], device_publishers: [device]}
