# Seed 001 (Hojaij 2013): two-phase servoing of the Barrett WAM 4-DoF + wrist pan-tilt (one 6-DoF
# arm, flange = camera frame) with an eye-in-hand Kinect over the textured grasp scene.
#   phase one ("targeted mode"): SIFT + FLANN salient matches (strength threshold + ratio test),
#     velocities from their image displacements (IBVS with measured depth; --law-phase1 pose: PBVS
#     on the rigid pose fitted to them); "search mode" when there are too few: a raster over the
#     pan-tilt and the WAM's base joint within the bounds below, until matches appear;
#   phase two: dense depth-map servoing, once the median match displacement is below
#     law.switch_threshold (px / f), back to phase one above law.back_threshold.
#   depthservo sweep configs/wam_kinect_two_phase.yaml --starts 16   # layouts x two-phase / dense alone
#   5.1's threshold study: depthservo sweep ... --sweep-layouts rig --sweep-switch-thresholds 0.01,0.03,0.1
#   depthservo run configs/wam_kinect_two_phase.yaml --seed 3             # a start in view
#   depthservo run configs/wam_kinect_two_phase.yaml --seed 0             # target out of view: search
#   depthservo run configs/wam_kinect_two_phase.yaml --seed 3 --dense-only
#   --set simulation.options.layout=plain|one_object|two_objects|cluttered   (thesis 4.3.2 / 5.3)
# The same experiment through the WAM's CAN protocol: configs/wam_kinect_two_phase_can.yaml.
name: wam_kinect_two_phase
description: "Seed 001: WAM + wrist pan-tilt + Kinect, search / feature / dense servoing"
clock: {type: sim}
simulation: {scene: grasp, seed: 1, options: {layout: poster}}
devices:
  arm:
    kind: arm
    backend: sim.wam_pantilt
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 320, height: 240, noise: true}
    mount: {parent: arm}
controller:
  type: two_phase
  devices: {camera: camera, arm: arm}
  params:
    law: {phase1: image, switch_threshold: 0.03}   # back to phase one above 2.5 x that
    search:
      start_after_s: 0.3
      budget_s: 40.0
      pattern:
        joints: [4, 0, 5]             # pan sweeps; WAM base joint and tilt step through levels
        span_rad: [1.0, 0.35, 0.75]     # around the joints where the target was lost
        levels: 3
        rate_rad_s: 1.0
        bounds_rad: [[-2.5, 2.5], [-1.5, 1.5], [-1.9, 1.9]]   # the workspace the scan may use
experiment:
  type: two_phase
  # starts 30-60 cm / 20-45 deg away; every 4th seed with the target out of view
  params: {seed: 0, translation_m: [0.30, 0.60], rotation_deg: [20.0, 45.0], out_of_view_every: 4}
