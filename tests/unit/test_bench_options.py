"""``depthservo bench`` options: ``--minutes`` belongs to the soak and is checked (one-line errors)."""

from __future__ import annotations

from tests.cli import run_cli


def test_soak_minutes_are_checked_and_belong_to_the_soak() -> None:
    for value in ("nan", "-1", "0", "1e9"):
        proc = run_cli("bench", "soak", "--minutes", value, timeout=120.0)
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert proc.returncode == 1 and len(lines) == 1 and "--minutes" in lines[0], proc.stderr
    proc = run_cli("bench", "transport", "--minutes", "1", timeout=120.0)
    assert proc.returncode == 1 and "`bench soak` only" in proc.stderr


def test_cloud_starts_are_checked_and_belong_to_the_cloud_check() -> None:
    proc = run_cli("bench", "dense-cloud", "--starts", "0", timeout=120.0)
    assert proc.returncode == 1 and "--starts" in proc.stderr and "at least one start" in proc.stderr
    proc = run_cli("bench", "transport", "--starts", "3", timeout=120.0)
    assert proc.returncode == 1 and "`bench dense-cloud` only" in proc.stderr
