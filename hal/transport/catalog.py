"""Backend catalogue: name -> "module:Class", imported only when a rig names it.

The ``zenoh.*`` backends are remote proxies for devices that ``depthservo serve`` publishes in
another process or on another machine (see hal/transport/proxy.py, docs/zenoh_transport.md).
"""

BACKENDS: dict[str, str] = {
    "zenoh.depth_camera": "hal.transport.proxy:RemoteDepthCamera",
    "zenoh.arm": "hal.transport.proxy:RemoteArm",
    "zenoh.pan_tilt": "hal.transport.proxy:RemotePanTilt",
    "zenoh.wheeled_base": "hal.transport.proxy:RemoteWheeledBase",
    "zenoh.imu": "hal.transport.proxy:RemoteImu",
}
