# An Intel RealSense D4xx on its own: record it, check it, or use it as the camera of your rig.
#   pip install 'depthservo[realsense]'
#   depthservo check configs/realsense_d435.yaml
#   depthservo record configs/realsense_d435.yaml --device camera --format mcap --frames 300 --out runs/d435
# The depth scale and intrinsics come from the camera; the filters are librealsense's own.
name: realsense_d435
description: "Intel RealSense D435 depth at 640x480, 30 Hz, with librealsense's filters"
clock: {type: wall}
devices:
  camera:
    kind: depth_camera
    backend: realsense
    params:
      serial: null             # the first camera found; set it when several are plugged in
      width: 640
      height: 480
      fps: 30
      decimation: 2            # 320x240 frames: plenty for dense servoing, 4x fewer pixels
      spatial: {magnitude: 2, smooth_alpha: 0.5, smooth_delta: 20, holes_fill: 0}
      temporal: {smooth_alpha: 0.4, smooth_delta: 20, persistence: 3}
      hole_filling: null       # keep holes as "no measurement": the dense law skips them
      min_depth_m: 0.2         # D435 minimum range at 640x480 is about 0.2 m (set yours)
      max_depth_m: 3.0
      timestamps: device       # the camera's global-time stamps mapped onto the rig clock
      stale_after_s: 0.25
