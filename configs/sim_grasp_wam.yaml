# Seed 001 test bed (Hojaij 2013): Barrett WAM 4-DoF with a PW70 pan-tilt on its wrist (one 6-DoF
# arm whose flange is the camera frame), the pan-tilt also reachable on its own, and a Kinect on
# the head looking at textured boxes (features for matching in the colour image).
name: sim_grasp_wam
description: "Seed 001 simulation: WAM + wrist pan-tilt + Kinect over textured objects"
clock: {type: sim}
simulation: {scene: grasp, seed: 1, options: {objects: 3}}
devices:
  arm:
    kind: arm
    backend: sim.wam_pantilt
    watchdog_timeout_s: 0.1
  wrist:
    kind: pan_tilt
    backend: sim.wam_wrist_pantilt
    mount: {parent: arm}
  camera:
    kind: depth_camera
    backend: sim.kinect
    params: {width: 320, height: 240, noise: true}
    mount: {parent: wrist}
