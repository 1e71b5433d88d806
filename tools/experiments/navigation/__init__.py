"""Seed 004: robot navigation with the depth visual gyroscope (Chen, Chai & Roth, J. Intell. Robot.
Syst. 2015): KURT2 driven once around the 61 m corridor loop, Kinect at 5 Hz, IMU and encoders at
100 Hz; the paper's filter (DVG yaw + IMU + encoders + ICP) against its baselines, all fed the
same data in one run (figures 5 and 6), and a map of the depth points placed with the estimate.

``params``, ``setup`` (the route and the driver), ``run``, ``metrics``, ``report`` (result.json,
trace.json, heading.png (fig. 5), trajectories.png (fig. 6d), map.ply and map.png (fig. 6a-c)).
"""
