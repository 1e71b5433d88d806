# Seed 001 through the WAM's own protocol path: the two-phase controller commands the thesis' 6-DoF
# arm through the `wam.pantilt_composite` driver (WAM pucks 1-4 + safety module, PW70 pan-tilt as
# PowerCube modules 12 and 13, on one CAN bus). In simulation the pucks and the modules are
# simulated peers (sim_backends/peers: wam_peer, powercube_peer) served in this process on a
# python-can virtual bus (experiment.params.simulated_arm); they move the pybullet WAM `arm_sim`
# that carries the Kinect. With `clock: {type: sim}` the driver's I/O cycles, the peers and the
# world run in lockstep simulated time (docs/can_drivers.md): deterministic on any machine.
#
#   depthservo run configs/wam_kinect_two_phase_can.yaml --seed 3
#
# One word selects the path: controller.devices.arm is `arm` (the CAN driver) here; `arm_sim` servoes
# the pybullet arm directly (configs/wam_kinect_two_phase.yaml is that rig without the driver).
# On the real arm: drop `simulation`, `arm_sim` and `experiment`, mount a real camera
# (kinect.freenect) on `arm`, set both parts' interface to socketcan / can0 and `clock: {type: wall}`
# (configs/wam_pantilt_can.yaml), and give the controller its reference.
name: wam_kinect_two_phase_can
description: "Seed 001 over CAN: WAM pucks + PW70 modules (simulated peers) driving the pybullet WAM"
clock: {type: sim}
simulation: {scene: grasp, seed: 1, options: {layout: poster}}
devices:
  arm_sim:
    kind: arm
    backend: sim.wam_pantilt
    params: {time_constant_s: 0.0}
    watchdog_timeout_s: 0.2
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 320, height: 240, noise: true}
    mount: {parent: arm_sim}
  arm:
    kind: arm
    backend: wam.pantilt_composite
    params:
      wam: {interface: virtual, channel: wam_two_phase, rate_hz: 250, control_mode: velocity}
      pantilt: {interface: virtual, channel: wam_two_phase, pan_id: 12, tilt_id: 13, cycle_hz: 100}
    watchdog_timeout_s: 0.1
controller:
  type: two_phase
  devices: {camera: camera, arm: arm}
  params:
    law: {phase1: image, switch_threshold: 0.03}
    search:
      start_after_s: 0.3
      budget_s: 40.0
      pattern:
        joints: [4, 0, 5]
        span_rad: [1.0, 0.35, 0.75]
        levels: 3
        rate_rad_s: 1.0
        bounds_rad: [[-2.5, 2.5], [-1.5, 1.5], [-1.9, 1.9]]
experiment:
  type: two_phase
  params:
    seed: 0
    translation_m: [0.30, 0.60]
    rotation_deg: [20.0, 45.0]
    out_of_view_every: 4
    simulated_arm: {serve: arm_sim, interface: virtual, channel: wam_two_phase, pan_tilt_ids: [12, 13]}
