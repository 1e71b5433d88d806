# "Use your own robot": a RealSense D435 in the hand of an arm, servoing with the dense depth law
# to a reference depth map (`--reference goal.png`, a 16-bit PNG at 5000 per metre, e.g. a frame
# taken from a bag; see the README). The arm here is the PA-10 behind its UDP bridge; put your
# arm's backend and its hand-eye transform (mount) in its place.
#   depthservo run configs/realsense_d435_pa10_dense.yaml --reference goal.png --record runs/servo
name: realsense_d435_pa10_dense
description: "RealSense D435 eye-in-hand on a PA-10, dense depth servoing to a reference map"
clock: {type: wall}
devices:
  arm:
    kind: arm
    backend: pa10.udp
    params: {host: 127.0.0.1, port: 50010, state_rate_hz: 200, heartbeat_period_s: 0.01}
    watchdog_timeout_s: 0.1
  camera:
    kind: depth_camera
    backend: realsense
    params:
      width: 640
      height: 480
      fps: 30
      decimation: 2
      spatial: {magnitude: 2, smooth_alpha: 0.5, smooth_delta: 20, holes_fill: 0}
      temporal: {smooth_alpha: 0.4, smooth_delta: 20, persistence: 3}
      min_depth_m: 0.2
      max_depth_m: 3.0
    # hand-eye transform: the camera's optical frame in the flange frame (measure yours)
    mount: {parent: arm, transform: {translation: [0.0, 0.05, 0.04], rpy_deg: [0, 0, 0]}}
controller:
  type: dense_depth
  devices: {camera: camera, arm: arm}
  params: {}
