# Seed 002 at the paper's own rate: "the pan-tilt unit was operated at a control frequency of
# 17.5 Hz": the camera at 18 Hz ("we operated the camera at 18 Hz ... to keep noise at a tolerable
# level": integration 30.6 ms + readout 25 ms = 55.6 ms a frame) and one control step every 57 ms,
# through the PowerCube CAN driver as configs/pantilt_tof_tracking.yaml (which runs at the camera's
# 30.3 Hz: 8 ms integration).
#
#   depthservo run configs/pantilt_tof_tracking_paper.yaml            # static sphere, figures 7-9
#   depthservo run configs/pantilt_tof_tracking_paper.yaml --moving   # 0.2 m/s across the view
#
# The hold (the sphere kept in the 0.02 rad band for 15 steps) lasts 0.86 s at 17.5 Hz. Timing as in
# configs/pantilt_tof_tracking.yaml: `clock: {type: sim}` runs driver, modules and world in lockstep
# simulated time (deterministic); `clock: {type: wall}` in real time, as with the real unit.
name: pantilt_tof_tracking_paper
description: "PBVS sphere tracking at the paper's 17.5 Hz, ToF camera (18 Hz) on a PW070 over CAN (seed 002)"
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
    params: {fx: 154.4, fy: 154.4, cx: 87.5, cy: 71.5, modulation_hz: 20.0e6, integration_time_s: 0.0306}
    mount: {parent: pan_tilt_sim}
  pan_tilt:
    kind: pan_tilt
    backend: powercube.pantilt
    params:
      interface: virtual
      channel: pbvs_tof_paper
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
    rate_hz: 17.5
    law:
      # the paper gives no gains; 3/s reproduces its figures (< 1 s, about 15 steps, no overshoot).
      # Through this CAN path at 17.5 Hz: k 3 -> 0.91 s (16 steps), 5 -> 0.57 s (10), no overshoot;
      # 7 (the 30.3 Hz rigs' gain) -> 0.34 s but 0.06 rad past the axis.
      k_pan: 3.0
      k_tilt: 3.0
      hold_band_rad: 0.02
      detector: {sphere_radius_m: 0.05}
experiment:
  type: pbvs_tracking
  params:
    duration_s: 3.0  # the run stops once the sphere held the band 15 steps (0.86 s at 17.5 Hz)
    moving_duration_s: 8.0
    moving_scene_options: {motion: linear, speed: 0.2, span: 0.6}
    simulated_modules: {serve: pan_tilt_sim, interface: virtual, channel: pbvs_tof_paper, module_ids: [1, 2]}
