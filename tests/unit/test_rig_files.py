"""Hostile rig files and command lines fail fast with one typed error line (issue 15, "Config and
command line"): each test replays one attack of that round.

Bounds: an in-process load must finish within ``LOAD_BOUND_S`` and a command within
``COMMAND_BOUND_S`` (both generous for a loaded 2-core machine; the attacks hung forever, or for
8 s and more, before).
"""

from __future__ import annotations

import codecs
import os
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from depthservo.hal.config import MAX_RIG_BYTES, load_rig
from depthservo.hal.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
LOAD_BOUND_S = 20.0
COMMAND_BOUND_S = 120.0

GOOD = {
    "name": "sim_rig",
    "simulation": {"scene": "sphere_pole", "seed": 2},
    "devices": {
        "head": {"kind": "pan_tilt", "backend": "sim.pantilt", "params": {"time_constant_s": 0.0}},
        "tof": {"kind": "depth_camera", "backend": "sim.tof", "mount": {"parent": "head"},
                "params": {"noise": False}},
    },
}


def alias_bomb(used: bool) -> str:
    """About 1 KB of YAML whose aliases expand to 9^9 strings (anchors in simulation.options)."""
    lines = ["name: bomb", "simulation:", "  scene: tabletop", "  options:"]
    lines.append('    l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]')
    for i in range(1, 9):
        lines.append(f"    l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    bomb = "*l8" if used else "0.1"
    lines += [
        "devices:",
        "  arm:",
        "    kind: arm",
        "    backend: sim.viper650",
        f"    watchdog_timeout_s: {bomb}",
        f"    params: {{initial_q: {'*l8' if used else 'null'}}}",
        "  camera:",
        "    kind: depth_camera",
        "    backend: sim.kinect",
        f"    params: {{noise: {'*l8' if used else 'true'}}}",
    ]
    text = "\n".join(lines) + "\n"
    assert len(text) < 1400
    return text


def bounded(fn: Callable[[], Any], seconds: float = LOAD_BOUND_S) -> BaseException | None:
    """Run ``fn`` in a thread; fail the test if it has not returned within ``seconds``."""
    box: list[BaseException | None] = [None]

    def run() -> None:
        try:
            fn()
        except BaseException as exc:
            box[0] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"still running after {seconds} s (a hang)"
    return box[0]


def refused(path: Path, *words: str) -> ConfigError:
    exc = bounded(lambda: load_rig(path))
    assert isinstance(exc, ConfigError), f"expected a ConfigError, got {exc!r}"
    text = str(exc)
    assert "\n" not in text and len(text) < 600, text
    assert str(path) in text
    for w in words:
        assert w in text, text
    return exc


def command(*args: str, timeout: float = COMMAND_BOUND_S) -> subprocess.CompletedProcess[str]:
    """The real command line in a child process (bounded), with OpenBLAS on one thread."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(
        [sys.executable, "-m", "depthservo.tools.cli", *args],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout, check=False,
    )


def one_error_line(proc: subprocess.CompletedProcess[str], prefix: str, *words: str) -> str:
    assert proc.returncode == 1, (proc.returncode, proc.stdout[-500:], proc.stderr[-2000:])
    lines = [ln for ln in proc.stderr.strip().splitlines() if not ln.startswith("pybullet build time")]
    assert len(lines) == 1 and lines[0].startswith(prefix), proc.stderr[-2000:]
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def write(tmp_path: Path, data: object, name: str = "rig.yaml") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


# ------------------------------------------------------------------------------------------------
# The file itself
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("used", [True, False], ids=["used", "unused"])
def test_a_1kb_alias_bomb_fails_fast(tmp_path: Path, used: bool) -> None:
    path = write(tmp_path, alias_bomb(used))
    refused(path, "alias")


def test_a_1kb_alias_bomb_fails_fast_in_check_and_check_json(tmp_path: Path) -> None:
    for used in (True, False):
        path = write(tmp_path, alias_bomb(used), f"bomb_{used}.yaml")
        one_error_line(command("check", str(path)), "depthservo check: error:", "alias")
        one_error_line(command("check", "--json", str(path)), "depthservo check: error:", "alias")


def test_a_recursive_alias_is_refused(tmp_path: Path) -> None:
    refused(write(tmp_path, "name: x\nsimulation: &s {options: {me: *s}}\n"), "line")


def test_duplicate_keys_are_refused(tmp_path: Path) -> None:
    text = yaml.safe_dump(GOOD) + "name: another_rig\n"
    refused(write(tmp_path, text), "duplicate key 'name'", "first at line")
    nested = "name: x\ndevices:\n  arm: {kind: arm, backend: sim.viper650, kind: pan_tilt}\n"
    refused(write(tmp_path, nested, "nested.yaml"), "duplicate key 'kind'")


@pytest.mark.parametrize(
    ("encoding", "words"),
    [("utf-16", "UTF-16"), ("utf-16-le", "NUL byte"), ("utf-32", "UTF-32"), ("latin-1", "not UTF-8")],
)
def test_files_that_are_not_utf8_are_refused(tmp_path: Path, encoding: str, words: str) -> None:
    path = tmp_path / "rig.yaml"
    path.write_bytes(("# température\n" + yaml.safe_dump(GOOD)).encode(encoding))
    refused(path, words, "UTF-8")


def test_a_utf8_bom_is_fine(tmp_path: Path) -> None:
    path = tmp_path / "rig.yaml"
    path.write_bytes(codecs.BOM_UTF8 + yaml.safe_dump(GOOD).encode())
    assert load_rig(path).name == "sim_rig"


def test_deep_nesting_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, "name: x\nsimulation: {options: {a: " + "[" * 5000 + "]" * 5000 + "}}\n")
    refused(path, "nested more than")
    block = "name: x\nsimulation:\n  options:\n" + "".join("  " * (i + 2) + f"k{i}:\n" for i in range(100))
    refused(write(tmp_path, block + "  " * 102 + "v: 1\n", "block.yaml"), "nested more than")


def test_dev_zero_fifos_folders_and_big_files_are_refused_without_reading_them(tmp_path: Path) -> None:
    refused(Path("/dev/zero"), "character device", "regular file")
    fifo = tmp_path / "rig.fifo"
    os.mkfifo(fifo)  # nobody writes: opening it for reading would block forever
    refused(fifo, "FIFO")
    refused(tmp_path, "folder")
    big = tmp_path / "big.yaml"
    with big.open("wb") as f:
        f.truncate(MAX_RIG_BYTES + 1)
    refused(big, "larger than")
    refused(tmp_path / "missing.yaml", "no such file")


def test_fifo_and_dev_zero_in_check(tmp_path: Path) -> None:
    fifo = tmp_path / "rig.fifo"
    os.mkfifo(fifo)
    one_error_line(command("check", str(fifo)), "depthservo check: error:", "FIFO")
    one_error_line(command("check", "--json", "/dev/zero"), "depthservo check: error:", "character device")


def test_a_yaml_syntax_error_is_one_line(tmp_path: Path) -> None:
    refused(write(tmp_path, "name: x\ndevices: {a: [\n"), "YAML syntax error at line")
    refused(write(tmp_path, "name: x\x07\n", "ctl.yaml"), "unacceptable character")


# ------------------------------------------------------------------------------------------------
# check refuses what run refuses
# ------------------------------------------------------------------------------------------------


def _with(path: str, value: Any) -> dict[str, Any]:
    data = yaml.safe_load(yaml.safe_dump(GOOD))
    *parents, last = path.split(".")
    node = data
    for key in parents:
        node = node.setdefault(key, {})
    node[last] = value
    return data


WRIST_ON_HEAD = {"kind": "pan_tilt", "backend": "sim.wam_wrist_pantilt", "mount": {"parent": "head"}}
RUN_REFUSES = [
    ("physics_dt", _with("simulation.physics_dt", 0.5), "simulation.physics_dt"),
    ("negative physics_dt", _with("simulation.physics_dt", -0.001), "simulation.physics_dt"),
    ("unknown scene", _with("simulation.scene", "moon_base"), "simulation.scene"),
    ("unknown simulation key", _with("simulation.gravity", 1.6), "simulation.gravity"),
    ("unknown scene option", _with("simulation.options", {"nope": 1}), "simulation.options.nope"),
    ("negative seed", _with("simulation.seed", -1), "simulation.seed"),
    ("mount cycle", _with("devices.head.mount", {"parent": "tof"}), "devices.head.mount.parent"),
    ("bad namespace", _with("transport", {"type": "zenoh", "namespace": "lab/**"}), "transport.namespace"),
    ("device params", _with("devices.tof.params", {"modulation_hz": -1}), "devices.tof.params.modulation_hz"),
    ("unknown device param", _with("devices.head.params", {"qd_maxx": 1.0}), "devices.head.params.qd_maxx"),
    ("wrist pan-tilt not on a WAM", _with("devices.wrist", WRIST_ON_HEAD), "devices.wrist.mount.parent"),
]


@pytest.mark.parametrize(("data", "key"), [r[1:] for r in RUN_REFUSES], ids=[r[0] for r in RUN_REFUSES])
def test_check_refuses_what_run_refuses(tmp_path: Path, data: dict[str, Any], key: str) -> None:
    err = refused(write(tmp_path, data))
    assert err.key_path == key, str(err)


def test_check_prints_one_line_for_a_bad_physics_dt(tmp_path: Path) -> None:
    path = write(tmp_path, _with("simulation.physics_dt", 0.5))
    one_error_line(command("check", str(path)), "depthservo check: error:", "simulation.physics_dt")
    good = write(tmp_path, GOOD, "good.yaml")
    proc = command("check", "--json", str(good))
    assert proc.returncode == 0, proc.stderr
    assert yaml.safe_load(proc.stdout)["devices"]["tof"]["params"]["noise"] is False


# ------------------------------------------------------------------------------------------------
# run and serve options
# ------------------------------------------------------------------------------------------------


def test_run_checks_the_output_folder_before_running() -> None:
    rig = REPO / "configs" / "viper650_kinect_dense.yaml"
    proc = command("run", str(rig), "--out", "/proc/forbidden")
    line = one_error_line(proc, "depthservo run: error:", "--out")
    assert "/proc/forbidden" in line
    assert not Path("/proc/forbidden").exists()


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--tick-ms", "0"), ("--tick-ms", "-5"), ("--tick-ms", "nan"), ("--tick-ms", "inf"),
        ("--state-ms", "0"), ("--state-ms", "nan"), ("--duration", "nan"),
    ],
)
def test_serve_refuses_bad_periods(flag: str, value: str) -> None:
    rig = REPO / "configs" / "viper650_kinect_dense.yaml"
    one_error_line(command("serve", str(rig), flag, value), "depthservo serve: error:", flag)
