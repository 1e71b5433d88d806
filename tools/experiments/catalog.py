"""Experiment catalogue: name -> "module:Experiment", imported only when a rig names it."""

EXPERIMENTS: dict[str, str] = {
    "dense_servo": "depthservo.tools.experiments.dense_servo.run:DenseServoExperiment",
    "two_phase": "depthservo.tools.experiments.two_phase.run:TwoPhaseExperiment",
    "pbvs_tracking": "depthservo.tools.experiments.pbvs_tracking.run:PbvsTrackingExperiment",
    "ibvs_points": "depthservo.tools.experiments.ibvs_points.run:IbvsExperiment",
    "navigation": "depthservo.tools.experiments.navigation.run:NavigationExperiment",
    "servo": "depthservo.tools.experiments.servo_run:ServoRun",
}
