# Client side: the PA-10 reached through the UDP bridge (start the server first, for example
# `depthservo pa10-bridge --rig configs/pa10_bridge_sim.yaml --key-file ~/.config/depthservo/pa10.key`).
# Protocol: docs/pa10_udp_protocol.md; the key (never in this file): docs/security.md.
name: pa10_udp
description: "Mitsubishi PA-10 over the UDP bridge"
clock: {type: wall}
devices:
  arm:
    kind: arm
    backend: pa10.udp
    params:
      host: 127.0.0.1
      port: 50010
      state_rate_hz: 200
      heartbeat_period_s: 0.01
      key_file: ~/.config/depthservo/pa10.key   # `depthservo pa10-bridge --new-key FILE` makes one
    watchdog_timeout_s: 0.1
