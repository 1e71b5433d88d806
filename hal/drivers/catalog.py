"""Backend catalogue: name -> "module:Class", imported only when a rig names it.

Real drivers that speak the devices' wire protocols (docs/can_drivers.md, docs/pa10_udp_protocol.md).
"""

BACKENDS: dict[str, str] = {
    "powercube.pantilt": "hal.drivers.powercube:PowerCubePanTilt",
    "wam.can": "hal.drivers.wam_puck:WamPuckArm",
    "wam.pantilt_composite": "hal.drivers.wam_composite:WamPanTiltArm",
    "pa10.udp": "hal.drivers.pa10_client:PA10UdpArm",
}
