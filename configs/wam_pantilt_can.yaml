# The thesis' 6-DoF arm on SocketCAN: Barrett WAM 4-DoF (pucks 1-4, safety module 10) and a
# Schunk PW70 pan-tilt (PowerCube modules 12 and 13) on the same bus. Set up a virtual bus with
#   sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
# and use channel can0 on the robot. See docs/can_drivers.md.
name: wam_pantilt_can
description: "WAM 4-DoF + PW70 pan-tilt over CAN (one 6-DoF arm)"
clock: {type: wall}
devices:
  arm:
    kind: arm
    backend: wam.pantilt_composite
    params:
      wam: {interface: socketcan, channel: vcan0, rate_hz: 500, control_mode: velocity}
      pantilt: {interface: socketcan, channel: vcan0, pan_id: 12, tilt_id: 13, cycle_hz: 100}
    watchdog_timeout_s: 0.1
