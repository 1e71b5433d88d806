# A stand-alone Schunk PW70 pan-tilt (two PowerCube modules) on SocketCAN. See docs/can_drivers.md.
name: pantilt_powercube
description: "PW70 pan-tilt over CAN (PowerCube M5 protocol)"
clock: {type: wall}
devices:
  pantilt:
    kind: pan_tilt
    backend: powercube.pantilt
    params: {interface: socketcan, channel: can0, pan_id: 1, tilt_id: 2, cycle_hz: 100, reply_timeout_s: 0.05}
    watchdog_timeout_s: 0.1
