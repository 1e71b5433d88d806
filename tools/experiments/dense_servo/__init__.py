"""Seed 000: dense depth-map servoing (Teulière & Marchand, "Direct 3D servoing using dense depth
maps", IROS 2012, section IV), on a simulated arm with an eye-in-hand depth camera.

``params`` (the start range, the occlusion script), ``setup`` (desired view, reference map, start
pose drawn in the paper's range with a view check, the scene events of figure 8), ``run`` (the
experiment), ``metrics`` (the result: converged and its reason from what the law saw, success
from ground truth), ``report`` (result.json, steps.json and the figures 5, 6 and 8); ``cloud``:
the real-data check (a virtual camera servoed inside a real Kinect frame of TUM fr1/xyz).
Basin sweeps of the experiment: :mod:`depthservo.tools.experiments.sweep`.
"""
