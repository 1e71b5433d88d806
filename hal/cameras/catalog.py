"""Backend catalogue: name -> "module:Class", imported only when a rig names it."""

BACKENDS: dict[str, str] = {
    "kinect.freenect": "depthservo.hal.cameras.kinect:KinectCamera",
    "tof.swissranger": "depthservo.hal.cameras.tof:SwissRangerCamera",
    "replay": "depthservo.hal.cameras.replay:ReplayCamera",
    "realsense": "depthservo.hal.cameras.realsense:RealSenseCamera",
}
