# Seed 000 test bed, devices only: ADEPT Viper 650 on a pedestal beside a low table, Kinect v1
# (320x240, noise on) on its flange. The arm starts with the camera at the scene's desired view
# (straight down, 1.0 m above the table top); poses 15 cm / 22 deg around it are reachable.
#   depthservo check configs/sim_tabletop_viper650.yaml
name: sim_tabletop_viper650
description: "Seed 000 simulation: Viper 650 + eye-in-hand Kinect over the tabletop scene"
clock: {type: sim}
simulation:
  scene: tabletop          # or "000"
  seed: 0
  physics_dt: 0.002
  options: {table_height: 0.40, camera_distance: 1.0, bear: true}
devices:
  arm:
    kind: arm
    backend: sim.viper650
    params: {time_constant_s: 0.02, max_linear_speed: 0.2, max_angular_speed: 0.7}
    watchdog_timeout_s: 0.1
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 320, height: 240, noise: true}
    mount: {parent: arm, transform: {translation: [0.0, 0.0, 0.06], rpy_deg: [0, 0, 0]}}
