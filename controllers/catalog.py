"""Controller catalogue: type name -> "module:Spec" (a :class:`~depthservo.controllers.controller.
ControllerSpec`), imported only when a rig names it. Third-party packages add types under the
entry-point group ``depthservo.controllers``."""

CONTROLLERS: dict[str, str] = {
    "dense_depth": "depthservo.controllers.specs:DenseDepthController",
    "navigator": "depthservo.controllers.navigator:NavigatorController",
    "ibvs_points": "depthservo.controllers.specs:IbvsPointsController",
    "pbvs_tracking": "depthservo.controllers.specs:PbvsTrackingController",
    "two_phase": "depthservo.controllers.specs:TwoPhaseController",
}
