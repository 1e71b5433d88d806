"""Test-only child process: the simulated seed-001 rig (WAM + pan-tilt + Kinect) served over Zenoh.

    python -m tests.hil.two_phase_serve CONFIG --reference-out REF.npz

Sets the two-phase experiment up as the in-process run does (the reference colour + depth frame
at the target view, then the seeded start), writes the reference to ``--reference-out`` (npz:
depth, color, timestamp, sequence), and serves the rig's devices in real time (the test reads
where the camera ended up through the arm's proxy). Never imported by library code.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from typing import cast

import numpy as np

from depthservo.hal.config import load_rig
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.hal.rig import build_rig
from depthservo.hal.transport.server import RigServer
from depthservo.hal.transport.session import open_session
from depthservo.tools.experiments.two_phase.params import TwoPhaseParams
from depthservo.tools.experiments.two_phase.setup import TwoPhaseSetup


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    ap = argparse.ArgumentParser(prog="two_phase_serve")
    ap.add_argument("config")
    ap.add_argument("--reference-out", required=True)
    a = ap.parse_args(argv)
    config = load_rig(a.config)
    assert config.experiment is not None
    params = TwoPhaseParams.model_validate(config.experiment.params)
    rig = build_rig(config, source=a.config)
    rig.activate()
    arm, camera = cast(Arm, rig["arm"]), cast(DepthCamera, rig["camera"])
    setup = TwoPhaseSetup(rig, arm, camera, params)
    ref = setup.take_reference()
    np.savez(
        a.reference_out, depth=ref.depth, color=ref.color, timestamp=ref.timestamp, sequence=ref.sequence
    )
    setup.go_to_start()
    arm.deactivate()  # the remote controller activates it
    ns = config.transport.namespace
    session = open_session(config.transport)
    server = RigServer(rig, session, namespace=ns)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps({"serving": ns, "reference": a.reference_out}), flush=True)
    try:
        server.serve(stop)
    finally:
        server.close()
        session.close()
        rig.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
