"""The README's "A rig file" example is a valid rig (devices, controller, experiment)."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from depthservo.hal.config import parse_rig

REPO = Path(__file__).resolve().parents[2]


def test_the_readme_rig_example_is_a_valid_rig() -> None:
    text = (REPO / "README.md").read_text()
    section = text[text.index("## A rig file") :]
    block = re.search(r"```yaml\n(.*?)```", section, flags=re.S)
    assert block is not None
    rig = parse_rig(yaml.safe_load(block.group(1)), "README.md")
    assert rig.controller is not None and rig.controller.type == "dense_depth"
    assert rig.experiment is not None and rig.experiment.type == "dense_servo"
    assert set(rig.devices) == {"arm", "camera"}
