"""``depthservo bench loop``'s instrumentation: the split covers the iteration, the right parts.

Correctness only (which category gets time, and that they add up), never how much.
"""

from __future__ import annotations

import math

import pytest

from depthservo.tools.bench.loop import CATEGORIES, LoopProfiler, dense_loop, pbvs_loop


def _check_rows(prof_rows: list[dict[str, float]]) -> None:
    assert prof_rows
    for row in prof_rows:
        assert all(row[c] >= 0.0 for c in CATEGORIES)
        assert sum(row[c] for c in CATEGORIES) == pytest.approx(row["iteration"], rel=1e-9, abs=1e-9)


def test_dense_loop_split_names_render_law_and_kinematics():
    fig = dense_loop(5)
    assert fig["dense_iterations"] >= 3
    for cat in ("render", "sensor_model", "law", "kinematics", "safety", "command", "simulation"):
        assert fig[f"dense_{cat}_ms"] > 0.0, cat
    shares = [fig[f"dense_{c}_share"] for c in CATEGORIES]
    assert sum(shares) == pytest.approx(1.0, abs=0.01)


def test_pbvs_lockstep_split_has_no_kinematics_and_the_run_reports_its_rate_ratio():
    fig, result = pbvs_loop(6)
    assert fig["pbvs_kinematics_ms"] == 0.0
    assert fig["pbvs_law_ms"] > 0.0 and fig["pbvs_render_ms"] > 0.0
    assert fig["pbvs_simulation_ms"] > 0.0  # lockstep: the CAN cycles and the world run in sleep_until
    assert result.camera_rate_hz == pytest.approx(1.0 / 0.033, rel=1e-6)
    assert math.isfinite(result.rate_ratio)
    assert "x the camera's" in result.headline()
    assert result.summary()["rate_ratio"] == result.rate_ratio


def test_profiler_rows_add_up_to_the_iteration():
    prof = LoopProfiler()
    calls = []

    class Dev:
        def set_joint_velocity(self, qd):
            calls.append("joint")
            return self._write_joint_velocity(qd)

        def _write_joint_velocity(self, qd):
            calls.append("write")

    class Rec:
        law_ms = 0.0

    class FakeRig:
        def __init__(self):
            self.clock = type("C", (), {"sleep_until": lambda self, t: None})()
            self.devices = {"cam": type("Cam", (), {"read": lambda self: 1})(), "dev": Dev()}

        def resource(self, key):
            return None

        def __getitem__(self, name):
            return self.devices[name]

    rig = FakeRig()
    prof.instrument(rig, "cam", "dev")
    for _ in range(4):
        rig["cam"].read()
        rig["dev"].set_joint_velocity([0.0])
        rig.clock.sleep_until(0.0)
        prof(Rec(), None, None)  # type: ignore[arg-type]
    assert calls == ["joint", "write"] * 4
    assert len(prof.rows) == 3
    _check_rows(prof.rows)
    assert all(r["law"] == 0.0 and r["kinematics"] == 0.0 for r in prof.rows)
