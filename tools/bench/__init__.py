"""Benchmarks: target name -> ``"module:function"``; each function takes ``quick`` and returns a
flat dict of figures (the command prints them, and one JSON line with ``--json``)."""

TARGETS: dict[str, str] = {
    "sim-camera": "tools.bench.sim_camera:run",
    "dense-servo": "tools.bench.dense_servo:run",
    "transport": "tools.bench.transport:run",
    "pa10-bridge": "tools.bench.pa10_bridge:run",
    "can": "tools.bench.can_bus:run",
    "pbvs": "tools.bench.pbvs:run",
    "ibvs": "tools.bench.ibvs:run",
}
