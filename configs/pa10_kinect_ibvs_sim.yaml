# Seed 003 (D-IBVS, "Guidance of robot arms using depth data from RGB-D camera"):
# IBVS on four circular marks with the depth of each
# feature from a Kinect on a Mitsubishi PA-10 -- direct variant: the simulated PA-10 in this
# process, no UDP bridge (configs/pa10_kinect_ibvs.yaml goes through the bridge).
#   depthservo run configs/pa10_kinect_ibvs_sim.yaml --law-depth {desired,current,mean}
#   depthservo run configs/pa10_kinect_ibvs_sim.yaml --compare
# Geometry (controllers/ibvs_scenario.py): board 0.4 m in front of the PA-10, goal camera 0.85 m
# above it looking down, start pose from PnP so that the images show the paper's pixels (eq. 4).
# Camera mount: equation (3) of the paper (t = (-15, 155, 0) mm, camera along the flange x axis).
name: pa10_kinect_ibvs_sim
description: "Seed 003: PA-10 with an eye-in-hand Kinect servoing on four marks (direct simulation)"
clock: {type: sim}
simulation:
  scene: marks
  seed: 0
  options:
    board_x: 0.4
    mark_radius: 0.025
    # the mark centres that reproduce the paper's pixels (controllers/ibvs_scenario.py paper_scenario)
    centres: [[0.5105, 0.0874], [0.5008, -0.0988], [0.3000, 0.0988], [0.2887, -0.0874]]
devices:
  arm:
    kind: arm
    backend: sim.pa10
    # the goal configuration (found by the inverse kinematics from experiment.params.ik_seed)
    params: {initial_q: [0.7854, 0.3578, 0.5201, 1.6825, 2.3108, 1.508, -0.6912], time_constant_s: 0.02}
    watchdog_timeout_s: 0.2
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 640, height: 480, noise: true}
    mount: {parent: arm, transform: {translation: [-0.015, 0.155, 0.0], rpy_deg: [-90, 0, -90]}}
controller:
  type: ibvs_points
  devices: {camera: camera, arm: arm}
  params:
    law: {gain: 0.5, depth: current}
    period_s: 0.05
experiment:
  type: ibvs_points
  params:
    goal_distance_m: 0.85
    board_center: [0.4, 0.0, 0.022]
    mark_radius_m: 0.025
    ik_seed: [0.7854, 0.3578, 0.5201, 1.6825, 2.3108, 1.508, -0.6912]
