"""pybullet-backed fakes of the seed robots and sensors, and simulated protocol peers."""
