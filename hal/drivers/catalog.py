"""Backend catalogue: name -> "module:Class", imported only when a rig names it.

Real drivers that speak the devices' wire protocols (docs/can_drivers.md, docs/pa10_udp_protocol.md).
"""

BACKENDS: dict[str, str] = {
    "powercube.pantilt": "depthservo.hal.drivers.powercube:PowerCubePanTilt",
    "wam.can": "depthservo.hal.drivers.wam_puck:WamPuckArm",
    "wam.pantilt_composite": "depthservo.hal.drivers.wam_composite:WamPanTiltArm",
    "kurt2.can": "depthservo.hal.drivers.kurt2:Kurt2Base",
    "xsens.mti": "depthservo.hal.drivers.xsens:XsensMti",
    "pa10.udp": "depthservo.hal.drivers.pa10_client:PA10UdpArm",
}
