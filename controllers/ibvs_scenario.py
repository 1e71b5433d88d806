"""The geometry of the seed-003 experiment: four marks on a board, the goal and start camera poses.

The paper (003_0162cc40ab6a33d5.txt, equation 4) gives the image positions of the four mark
centroids at 640x480, at the start and at the goal::

    s  = [316,42; 408,41; 325,158; 412,153]
    s* = [349,177; 464,183; 457,314; 342,307]

The goal list is in another cyclic order than the start list (its third and fourth points trade
sides, which no rigid motion of a planar target can do), so the goal points are matched to the
start points by geometry (:func:`depthservo.controllers.point_features.match_by_geometry`).

Construction (pure, no simulator): the goal pixels are back-projected onto a board parallel to
the goal image plane at ``goal_distance_m`` (all four desired depths equal it, as in the paper's
first experiment); the start camera pose is the PnP solution (cv2.solvePnP, IPPE then
Levenberg-Marquardt) of the start pixels for those marks. With the Kinect's default intrinsics
(fx = fy = 525, cx = 319.5, cy = 239.5) both views reproduce the paper's pixels within 0.75 px.

Default layout (the sim scene ``marks``): the board lies flat 0.4 m in front of the PA-10 base
(world origin, z up), its top at z = 0.022 m; the goal camera looks straight down from 0.85 m
with the centroid of the marks at the board centre (0.4, 0, 0.022); the start camera is 0.96 to
1.05 m from the marks, tilted by 22 deg. Mark centres (world, m)::

    (0.5105, 0.0874), (0.5008, -0.0988), (0.3000, 0.0988), (0.2887, -0.0874)   (z = 0.022)

(:attr:`IbvsScenario.world_P_marks`, in the order of the paper's start list.)

The camera mount is equation (3) of the paper: the 6x6 twist matrix T_EC from the camera to the
end-effector, in mm. Its rotation block is e_R_c and its upper-right block [e_t_c]x e_R_c, which
gives e_t_c = (-15, 155, 0) mm and e_R_c = Rz(-90 deg) Rx(-90 deg) (the camera looks along the
end-effector x axis): :func:`paper_e_T_c`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from depthservo.controllers.point_features import match_by_geometry
from depthservo.hal.kinematics import transform_inverse, vee
from depthservo.hal.types import CameraIntrinsics, DepthFrame, FloatArray

#: Kinect v1 default colour/depth intrinsics at 640x480 (shared/REFERENCE.md).
KINECT_640 = CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)

#: Equation (4) of the paper, in the paper's order (pixels at 640x480).
PAPER_START_PX: FloatArray = np.array([[316, 42], [408, 41], [325, 158], [412, 153]], dtype=np.float64)
PAPER_GOAL_PX: FloatArray = np.array([[349, 177], [464, 183], [457, 314], [342, 307]], dtype=np.float64)

#: Equation (3) of the paper: camera-to-end-effector twist matrix, translations in mm.
PAPER_T_EC_MM: FloatArray = np.array(
    [
        [0, 0, 1, 0, -155, 0],
        [-1, 0, 0, 0, -15, 0],
        [0, -1, 0, 15, 0, -155],
        [0, 0, 0, 0, 0, 1],
        [0, 0, 0, -1, 0, 0],
        [0, 0, 0, 0, -1, 0],
    ],
    dtype=np.float64,
)

#: Goal camera orientation: looking straight down (camera z = world -z) with image right = world -y
#: and image down = world -x, as the "desired" view of the sim scene ``marks`` (columns: camera x,
#: y, z axes in world coordinates).
LOOKING_DOWN: FloatArray = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

#: Centre of the mark layout on the board top (world, m): 0.4 m in front of the PA-10 base (at the
#: world origin), on the sim scene's board (surface 0.02 m, marks 2 mm thick). With the camera
#: looking down from ~1 m the PA-10 works near the top of its workspace: at x = 0.4 m both the goal
#: and the start configurations keep the smallest singular value of the Jacobian above 0.2 and
#: every joint more than 20 deg from its limits (further out the start pose nears a singularity).
DEFAULT_BOARD_CENTER: tuple[float, float, float] = (0.4, 0.0, 0.022)

#: Goal camera-board distance (m): inside the Kinect's range (0.8-4 m) at the goal and at the start
#: (0.96-1.05 m), and low enough for the PA-10 to reach the start pose comfortably.
DEFAULT_GOAL_DISTANCE_M = 0.85


def paper_e_T_c(t_ec_mm: FloatArray = PAPER_T_EC_MM) -> FloatArray:
    """The camera pose in the end-effector frame (metres) from a twist matrix like equation (3).

    T_EC = [[R, [t]x R], [0, R]] (depthservo.hal.kinematics.twist_matrix of e_T_c), so R is its rotation
    block and t = vee(T_EC[:3, 3:] R^T); mm are turned into metres. For equation (3):
    t = (-0.015, 0.155, 0) m and R = Rz(-90 deg) Rx(-90 deg), i.e. the rig mount
    ``{translation: [-0.015, 0.155, 0.0], rpy_deg: [-90, 0, -90]}``.
    """
    v = np.asarray(t_ec_mm, dtype=np.float64)
    r = v[:3, :3]
    t = vee(v[:3, 3:] @ r.T) / 1000.0
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = t
    return out


def project_points(
    world_T_camera: FloatArray, world_P: FloatArray, intrinsics: CameraIntrinsics
) -> tuple[FloatArray, FloatArray]:
    """Pinhole projection: pixels (N, 2) and depths Z (N,) of world points seen by a camera."""
    c_T_w = transform_inverse(world_T_camera)
    pc = world_P @ c_T_w[:3, :3].T + c_T_w[:3, 3]
    z = pc[:, 2]
    u = intrinsics.fx * pc[:, 0] / z + intrinsics.cx
    v = intrinsics.fy * pc[:, 1] / z + intrinsics.cy
    return np.column_stack((u, v)), z


@dataclass(frozen=True)
class IbvsScenario:
    """Marks (world), their board, and the goal and start camera poses of the seed-003 task.

    Points are in the order of the paper's start list (``paper_start_px``); ``paper_goal_px`` is the
    paper's goal list put in that order. ``intrinsics`` is the resolution the pixels refer to;
    :meth:`at_resolution` gives the same geometry for another image size.
    """

    intrinsics: CameraIntrinsics
    world_P_marks: FloatArray
    world_T_board: FloatArray
    mark_radius_m: float
    world_T_goal_camera: FloatArray
    world_T_start_camera: FloatArray
    paper_start_px: FloatArray
    paper_goal_px: FloatArray

    def project(
        self, world_T_camera: FloatArray, intrinsics: CameraIntrinsics | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Pixels (4, 2) and depths (4,) of the mark centres from a camera pose."""
        return project_points(world_T_camera, self.world_P_marks, intrinsics or self.intrinsics)

    @property
    def goal_px(self) -> FloatArray:
        return self.project(self.world_T_goal_camera)[0]

    @property
    def start_px(self) -> FloatArray:
        return self.project(self.world_T_start_camera)[0]

    @property
    def goal_depths(self) -> FloatArray:
        return self.project(self.world_T_goal_camera)[1]

    def fit_error_px(self) -> float:
        """Largest distance between the scenario's projections and the paper's pixels."""
        ds = np.linalg.norm(self.start_px - self.paper_start_px, axis=1)
        dg = np.linalg.norm(self.goal_px - self.paper_goal_px, axis=1)
        return float(max(ds.max(), dg.max()))

    def at_resolution(self, width: int, height: int) -> IbvsScenario:
        """The same poses and marks for an image of another size; the paper's pixels are scaled."""
        src, dst = self.intrinsics, self.intrinsics.scaled(width, height)

        def scale(px: FloatArray) -> FloatArray:
            return np.column_stack(
                (
                    (px[:, 0] + 0.5) * dst.width / src.width - 0.5,
                    (px[:, 1] + 0.5) * dst.height / src.height - 0.5,
                )
            )

        return replace(
            self,
            intrinsics=dst,
            paper_start_px=scale(self.paper_start_px),
            paper_goal_px=scale(self.paper_goal_px),
        )

    def goal_T_start(self) -> FloatArray:
        """Pose of the start camera in the goal camera frame."""
        return transform_inverse(self.world_T_goal_camera) @ self.world_T_start_camera


def paper_scenario(
    goal_distance_m: float = DEFAULT_GOAL_DISTANCE_M,
    board_center: tuple[float, float, float] | FloatArray = DEFAULT_BOARD_CENTER,
    world_R_goal_camera: FloatArray = LOOKING_DOWN,
    mark_radius_m: float = 0.025,
    intrinsics: CameraIntrinsics = KINECT_640,
    max_fit_error_px: float = 2.0,
) -> IbvsScenario:
    """Marks and poses that reproduce the paper's start and goal pixels (equation 4).

    The board is the plane at ``goal_distance_m`` in front of the goal camera, which has the
    orientation ``world_R_goal_camera``; the goal camera is placed so that the centroid of the four
    marks is ``board_center``. ``intrinsics`` are the camera's at any resolution (the paper's
    pixels, given at 640x480, are scaled to it). Raises ``ValueError`` when the PnP start pose
    misses the paper's pixels by more than ``max_fit_error_px`` (at 640x480).
    """
    if not goal_distance_m > 0.0:
        raise ValueError(f"paper_scenario: goal_distance_m must be > 0, got {goal_distance_m}")
    r_wg = np.asarray(world_R_goal_camera, dtype=np.float64)
    is_rotation = r_wg.shape == (3, 3) and np.allclose(r_wg @ r_wg.T, np.eye(3), atol=1e-9)
    if not is_rotation or np.linalg.det(r_wg) < 0:
        raise ValueError("paper_scenario: world_R_goal_camera must be a rotation matrix")
    # scale the pixels if the caller's intrinsics are of another resolution than 640x480
    sx, sy = intrinsics.width / 640.0, intrinsics.height / 480.0

    def scaled(px: FloatArray) -> FloatArray:
        return np.column_stack(((px[:, 0] + 0.5) * sx - 0.5, (px[:, 1] + 0.5) * sy - 0.5))

    start_px = scaled(PAPER_START_PX)
    goal_raw = scaled(PAPER_GOAL_PX)
    goal_px = goal_raw[match_by_geometry(goal_raw, start_px)]

    # marks on the plane Z = goal_distance of the goal camera, their centroid on the board centre
    rays = np.column_stack(
        (
            (goal_px[:, 0] - intrinsics.cx) / intrinsics.fx,
            (goal_px[:, 1] - intrinsics.cy) / intrinsics.fy,
            np.ones(4),
        )
    )
    goal_P = rays * goal_distance_m
    w_T_g = np.eye(4)
    w_T_g[:3, :3] = r_wg
    w_T_g[:3, 3] = np.asarray(board_center, dtype=np.float64) - r_wg @ goal_P.mean(axis=0)
    world_P = goal_P @ r_wg.T + w_T_g[:3, 3]

    k = intrinsics.K
    ok, rvec, tvec = cv2.solvePnP(goal_P, start_px, k, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("paper_scenario: PnP found no start pose for the paper's pixels")
    ok, rvec, tvec = cv2.solvePnP(
        goal_P, start_px, k, None, rvec=rvec, tvec=tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE
    )
    start_T_goal = np.eye(4)
    start_T_goal[:3, :3] = cv2.Rodrigues(rvec)[0]
    start_T_goal[:3, 3] = tvec.ravel()
    w_T_s = w_T_g @ transform_inverse(start_T_goal)

    # board frame: origin at the marks' centre, z towards the goal camera, x along mark 1 -> 2
    board = np.eye(4)
    z_axis = -w_T_g[:3, 2]
    x_axis = world_P[1] - world_P[0]
    x_axis -= z_axis * float(x_axis @ z_axis)
    x_axis /= np.linalg.norm(x_axis)
    board[:3, 0], board[:3, 1], board[:3, 2] = x_axis, np.cross(z_axis, x_axis), z_axis
    board[:3, 3] = world_P.mean(axis=0)

    scenario = IbvsScenario(
        intrinsics=intrinsics,
        world_P_marks=world_P,
        world_T_board=board,
        mark_radius_m=float(mark_radius_m),
        world_T_goal_camera=w_T_g,
        world_T_start_camera=w_T_s,
        paper_start_px=start_px,
        paper_goal_px=goal_px,
    )
    err = scenario.fit_error_px()
    if err > max_fit_error_px * max(sx, sy):
        raise ValueError(f"paper_scenario: the poses miss the paper's pixels by {err:.2f} px")
    return scenario


def synthetic_frame(
    scenario: IbvsScenario,
    world_T_camera: FloatArray,
    intrinsics: CameraIntrinsics | None = None,
    timestamp: float = 0.0,
    hidden: tuple[int, ...] = (),
    board_grey: int = 220,
    mark_grey: int = 25,
) -> DepthFrame:
    """An analytic view of the board: dark discs (cv2.circle, radius f r / Z) on a light plane.

    The depth map is the exact depth of the (unbounded) board plane at every pixel; marks listed
    in ``hidden`` are not drawn. For tests and benchmarks without a simulator.
    """
    k = intrinsics or scenario.intrinsics
    px, z = scenario.project(world_T_camera, k)
    color = np.full((k.height, k.width, 3), board_grey, np.uint8)
    for i, ((u, v), zi) in enumerate(zip(px, z, strict=True)):
        if i in hidden or zi <= 0:
            continue
        r = scenario.mark_radius_m * k.fx / zi
        cv2.circle(
            color, (round(u * 16), round(v * 16)), round(r * 16), (mark_grey,) * 3, -1, cv2.LINE_8, shift=4
        )
    c_T_b = transform_inverse(world_T_camera) @ scenario.world_T_board
    n, p0 = c_T_b[:3, 2], c_T_b[:3, 3]
    x, y = k.normalised_grid()
    denom = n[0] * x + n[1] * y + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(np.abs(denom) > 1e-9, float(n @ p0) / denom, 0.0)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    return DepthFrame(depth, k, timestamp, color=color)
