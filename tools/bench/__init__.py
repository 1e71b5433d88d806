"""Benchmarks: target name -> ``"module:function"``; each function takes ``quick`` and returns a
flat dict of figures (the command prints them, and one JSON line with ``--json``)."""

TARGETS: dict[str, str] = {
    "sim-camera": "depthservo.tools.bench.sim_camera:run",
    "dense-servo": "depthservo.tools.bench.dense_servo:run",
    "dense-cloud": "depthservo.tools.bench.dense_cloud:run",
    "transport": "depthservo.tools.bench.transport:run",
    "pa10-bridge": "depthservo.tools.bench.pa10_bridge:run",
    "can": "depthservo.tools.bench.can_bus:run",
    "pbvs": "depthservo.tools.bench.pbvs:run",
    "ibvs": "depthservo.tools.bench.ibvs:run",
    "sensor-realism": "depthservo.tools.bench.sensor_realism:run",
    "navigation": "depthservo.tools.bench.navigation:run",
    "ibvs-findings": "depthservo.tools.bench.ibvs:findings",
    "loop": "depthservo.tools.bench.loop:run",
    "soak": "depthservo.tools.bench.soak:run",
    "two-phase": "depthservo.tools.bench.two_phase:run",
}
