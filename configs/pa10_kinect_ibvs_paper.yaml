# Seed 003 (D-IBVS) at the paper's own settings: 640x480 images and the paper's loop period of
# about 110 ms (Table 1: 100.58 ms image processing + 0.80 ms law + 9.14 ms network), the PA-10
# driven through the UDP bridge, lambda = 0.5 (section 5).
#   depthservo run configs/pa10_kinect_ibvs_paper.yaml --compare
#   depthservo run configs/pa10_kinect_ibvs_paper.yaml --law-depth desired --law-desired-depth-m 0.85
# Same rig as configs/pa10_kinect_ibvs.yaml (simulated PA-10 behind the bridge server in this
# process, paced in real time) with longer timeouts: the simulator, the bridge server and the
# controller share one Python interpreter, and a 640x480 render holds it for 0.1-0.3 s on a loaded
# 2-core machine (the bridge's defaults, 75 ms heartbeat / 100 ms commands, are for separate
# machines). When a render takes longer than the period, the iteration takes the render's time
# (result.json: median_period_s) and the simulation slips rather than jumps (ArmBackend max_step_s).
# The same settings in lockstep time, without the bridge:
#   depthservo run configs/pa10_kinect_ibvs_sim.yaml --compare --resolution 640x480 --set controller.params.period_s=0.11
name: pa10_kinect_ibvs_paper
description: "Seed 003 at the paper's settings: 640x480, 110 ms loop, PA-10 over the UDP bridge"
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
  pa10_sim:
    kind: arm
    backend: sim.pa10
    params: {initial_q: [0.7854, 0.3578, 0.5201, 1.6825, 2.3108, 1.508, -0.6912], time_constant_s: 0.02}
    watchdog_timeout_s: 1.5
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 640, height: 480, noise: true}
    mount: {parent: pa10_sim, transform: {translation: [-0.015, 0.155, 0.0], rpy_deg: [-90, 0, -90]}}
  arm:
    kind: arm
    backend: pa10.udp
    params: {host: 127.0.0.1, port: 50014, state_rate_hz: 200, heartbeat_period_s: 0.01, state_timeout_s: 2.0}
    watchdog_timeout_s: 1.5
controller:
  type: ibvs_points
  devices: {camera: camera, arm: arm}
  params:
    law: {gain: 0.5, depth: current}
    period_s: 0.11
experiment:
  type: ibvs_points
  params:
    goal_distance_m: 0.85
    board_center: [0.4, 0.0, 0.022]
    mark_radius_m: 0.025
    ik_seed: [0.7854, 0.3578, 0.5201, 1.6825, 2.3108, 1.508, -0.6912]
    bridge: {serve: pa10_sim, heartbeat_timeout_s: 2.0, command_timeout_s: 1.5}
