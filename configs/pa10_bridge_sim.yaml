# Server side of the PA-10 UDP bridge (seed 003) in simulation: the pybullet PA-10 behind
# `depthservo pa10-bridge --rig configs/pa10_bridge_sim.yaml --key-file ~/.config/depthservo/pa10.key`
# (clients: configs/pa10_udp.yaml, with the same key file; docs/security.md).
name: pa10_bridge_sim
description: "Simulated Mitsubishi PA-10 served by the UDP bridge"
clock: {type: sim}
simulation: {scene: empty, seed: 0}
devices:
  arm:
    kind: arm
    backend: sim.pa10
    params: {initial_q: [0.0, 0.5, 0.0, 1.2, 0.0, 0.8, 0.0], visual: false, time_constant_s: 0.02}
    watchdog_timeout_s: 0.1
