# Replay of the real TUM RGB-D fr1/xyz excerpt (37 Kinect v1 frames with motion-capture ground
# truth) as a depth camera. The path is relative to this file: <repo>/../shared/data/tum_fr1_xyz.
# The folder has no intrinsics.yaml, so the TUM documented intrinsics are used
# (fx = fy = 525, cx = 319.5, cy = 239.5 at 640x480, depth = PNG / 5000).
name: replay_tum_fr1_xyz
description: real Kinect frames of TUM fr1/xyz served at their recorded rate, with ground truth
clock: {type: sim}
devices:
  camera:
    kind: depth_camera
    backend: replay
    params:
      path: ../../shared/data/tum_fr1_xyz
      rate: recorded
      loop: false
