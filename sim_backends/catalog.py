"""Backend catalogue: name -> "module:Class", imported only when a rig names it."""

BACKENDS: dict[str, str] = {
    "sim.viper650": "sim_backends.arms:SimViper650",
    "sim.viper850": "sim_backends.arms:SimViper850",
    "sim.wam_pantilt": "sim_backends.arms:SimWamPanTilt",
    "sim.wam_wrist_pantilt": "sim_backends.pantilt:SimWamWristPanTilt",
    "sim.pa10": "sim_backends.arms:SimPA10",
    "sim.pantilt": "sim_backends.pantilt:SimPanTilt",
    "sim.kinect": "sim_backends.cameras:SimKinect",
    "sim.tof": "sim_backends.cameras:SimToF",
    "sim.kurt2": "sim_backends.wheeled_base:SimKurt2",
    "sim.imu": "sim_backends.imu:SimImu",
}
