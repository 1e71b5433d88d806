# Seed 002 (time-of-flight PBVS tracking) as in the paper: a SwissRanger-like ToF camera on a
# Schunk PW070 pan-tilt commanded through the PowerCube CAN driver (M5 protocol, velocity mode).
#
#   depthservo run configs/pantilt_tof_tracking.yaml            # static sphere, figures 7-9
#   depthservo run configs/pantilt_tof_tracking.yaml --moving   # 0.2 m/s across the view
#
# The controller drives `pan_tilt`, the PowerCube driver (hal/drivers/powercube.py) on a python-can
# virtual bus. In simulation, two simulated PowerCube modules (sim_backends/peers/powercube_peer.py)
# answer on that bus in this process and move the pybullet PW070 `pan_tilt_sim` that carries the
# camera (experiment.params.simulated_modules); the camera runs at its 30 Hz frame rate.
#
# Timing is chosen by `clock.type` (docs/can_drivers.md, "Lockstep"):
#   clock: {type: sim}   lockstep (this file): the driver's 100 Hz I/O cycles, the modules and the
#                        world all run in simulated time on the rig's clock, no thread, no
#                        wall-clock wait; the same result on any machine, however loaded.
#   clock: {type: wall}  real time: the driver's I/O thread, a module thread, the world stepping
#                        itself at wall-clock pace -- as with the real unit (figures then depend
#                        on the machine).
# On the real unit: drop `pan_tilt_sim` and `simulated_modules`, set the driver's interface to
# socketcan / can0 (250 kbit/s), mount the camera (tof.swissranger) on `pan_tilt`, use
# `clock: {type: wall}` (a CAN driver on a simulated clock needs the virtual bus).
# The same law on the pybullet unit directly, in lockstep time: configs/pantilt_tof_tracking_sim.yaml.
name: pantilt_tof_tracking
description: "PBVS sphere tracking, ToF camera on a PW070 pan-tilt over CAN (seed 002)"
clock: {type: sim}
simulation:
  scene: sphere_pole
  seed: 0
  options: {distance: 1.2, pan_offset_deg: -20.0, tilt_offset_deg: -20.0}
devices:
  pan_tilt_sim:
    kind: pan_tilt
    backend: sim.pantilt
    params: {time_constant_s: 0.0}
    watchdog_timeout_s: 0.2
  camera:
    kind: depth_camera
    backend: sim.tof
    # the paper's "aperture of 50 degrees": fy = 72 / tan(25 deg) = 154.4 px (see the _sim rig)
    params: {fx: 154.4, fy: 154.4, cx: 87.5, cy: 71.5, modulation_hz: 20.0e6, integration_time_s: 0.008}
    mount: {parent: pan_tilt_sim}
  pan_tilt:
    kind: pan_tilt
    backend: powercube.pantilt
    params:
      interface: virtual
      channel: pbvs_tof
      pan_id: 1
      tilt_id: 2
      cycle_hz: 100
      reply_timeout_s: 0.15
      velocity_acceleration: [20.0, 20.0]
    watchdog_timeout_s: 0.2
controller:
  type: pbvs_tracking
  devices: {camera: camera, pan_tilt: pan_tilt}
  params:
    form: pan_tilt
    law:
      k_pan: 7.0
      k_tilt: 7.0
      hold_band_rad: 0.02
      detector: {sphere_radius_m: 0.05}
experiment:
  type: pbvs_tracking
  params:
    duration_s: 2.0
    moving_duration_s: 8.0
    moving_scene_options: {motion: linear, speed: 0.2, span: 0.6}
    simulated_modules: {serve: pan_tilt_sim, interface: virtual, channel: pbvs_tof, module_ids: [1, 2]}
