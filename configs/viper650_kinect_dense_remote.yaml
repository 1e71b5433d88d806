# Seed 000 split over Zenoh, controller side: the same arm and camera, reached through remote
# proxies (backend zenoh.*) of the devices that configs/viper650_kinect_dense_served.yaml serves.
# A controller cannot tell them from local devices; the camera mount gives the arm its e_T_c.
name: viper650_kinect_dense_remote
description: "Seed 000 controller side: remote Viper 650 + Kinect over Zenoh"
clock: {type: wall}                    # the server owns (simulated) time
devices:
  arm:
    kind: arm
    backend: zenoh.arm
    params: {connect_timeout_s: 10.0}
  camera:
    kind: depth_camera
    backend: zenoh.depth_camera
    params: {frame_timeout_s: 1.0}
    mount: {parent: arm, transform: {translation: [0.0, 0.0, 0.05], rpy_deg: [0, 0, 0]}}
controller:
  type: dense_depth
  devices: {camera: camera, arm: arm}
  params: {}
transport:
  type: zenoh
  namespace: depthservo/viper650
  connect: [tcp/127.0.0.1:7447]
  # auth: {user: controller, password: "..."}
