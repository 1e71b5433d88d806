"""Backend catalogue: name -> "module:Class", imported only when a rig names it."""

BACKENDS: dict[str, str] = {
    "kinect.freenect": "hal.cameras.kinect:KinectCamera",
    "tof.swissranger": "hal.cameras.tof:SwissRangerCamera",
    "replay": "hal.cameras.replay:ReplayCamera",
}
