# A ROS 2 bag (rosbag2 folder, .mcap or .db3) as a depth camera: recorded by `depthservo record
# --format mcap|rosbag2` or by any ROS 2 camera driver (e.g. realsense2_camera). Topics default to
# /camera/depth/image_rect_raw and its camera_info; name yours if they differ.
#   depthservo record configs/replay_bag.yaml --device camera --format tum --frames 1 --out goal
name: replay_bag
description: "depth frames of a ROS 2 bag served at their recorded rate"
clock: {type: sim}
devices:
  camera:
    kind: depth_camera
    backend: replay
    params:
      path: ${DEPTHSERVO_BAG}          # the bag folder or file ($VARS and ~ are expanded)
      format: rosbag2
      depth_topic: null                # e.g. /camera/camera/depth/image_rect_raw (realsense2_camera)
      camera_info_topic: null
      rate: recorded
