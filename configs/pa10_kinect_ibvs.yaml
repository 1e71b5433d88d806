# Seed 003 (D-IBVS, 003_0162cc40ab6a33d5.txt): IBVS on four circular marks with the depth of each
# feature from a Kinect on a Mitsubishi PA-10 driven through the UDP bridge, as in the paper.
#   depthservo run configs/pa10_kinect_ibvs.yaml --law-depth {desired,current,mean}
#   depthservo run configs/pa10_kinect_ibvs.yaml --compare
# The controller drives `arm`, the PA-10 UDP client (hal/drivers/pa10_client.py): camera twists
# become end-effector velocity datagrams through the twist matrix of the camera mount (equation 3).
# In simulation the bridge server (sim_backends/peers/pa10_server.py) runs in this process around
# the simulated PA-10 `pa10_sim` that carries the Kinect (controller.params.bridge), paced in real
# time. On the real robot: drop `pa10_sim` and `bridge`, point `arm` at the bridge beside the
# PA-10 controller, use backend kinect.freenect mounted on `arm`, and a wall clock.
name: pa10_kinect_ibvs
description: "Seed 003: PA-10 over the UDP bridge with an eye-in-hand Kinect servoing on four marks"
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
    watchdog_timeout_s: 0.3
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 640, height: 480, noise: true}
    mount: {parent: pa10_sim, transform: {translation: [-0.015, 0.155, 0.0], rpy_deg: [-90, 0, -90]}}
  arm:
    kind: arm
    backend: pa10.udp
    params: {host: 127.0.0.1, port: 50013, state_rate_hz: 200, heartbeat_period_s: 0.01, state_timeout_s: 0.5}
    watchdog_timeout_s: 0.3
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
    bridge: {serve: pa10_sim, heartbeat_timeout_s: 0.5, command_timeout_s: 0.3}
