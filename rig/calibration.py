"""Camera calibration from ChArUco views: intrinsics and distortion (``cv2.calibrateCamera``), and the camera's place
on the frame from the board seen at known platform poses (one PnP over the corners of every view in the mechanism
frame: SQPnP, refined by Levenberg-Marquardt).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cdpr_ti.config.camera import Camera
from rig.charuco import (
    CameraModel,
    Detection,
    Target,
    invert,
    pose_of,
    rigid,
    solve_pnp,
)

# Distortion models calibrate-camera offers: name -> (calibrateCamera flags, coefficients kept).
DISTORTION_MODELS = {
    "none": (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST, 0),
    "radial2": (cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST, 4),
    "standard": (cv2.CALIB_FIX_K3, 5),
    "full": (0, 5),
    "rational": (cv2.CALIB_RATIONAL_MODEL, 8),
}


@dataclass(frozen=True)
class Intrinsics:
    """Result of :func:`calibrate_intrinsics`: camera_matrix (3, 3) px, distortion (k,), RMS reprojection error px
    over all views, per_view_rms (v,) px, the indices of the images used (enough corners) and the image size."""

    camera_matrix: np.ndarray
    distortion: np.ndarray
    rms: float
    per_view_rms: np.ndarray
    used: list[int]
    image_size: tuple[int, int]

    def config_update(self) -> dict:
        """The camera config fields this calibration sets."""
        k = self.camera_matrix
        return {
            "image_size": list(self.image_size),
            "focal_length": [float(k[0, 0]), float(k[1, 1])],
            "principal_point": [float(k[0, 2]), float(k[1, 2])],
            "distortion": [float(v) for v in self.distortion],
        }


def detect_views(images: list[np.ndarray], target: Target, min_corners: int) -> list[tuple[int, Detection]]:
    """(index, detection) of every image with at least ``min_corners`` corners not all on one line."""
    views = []
    for i, image in enumerate(images):
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        detection = target.detect(gray)
        if detection.count >= min_corners and not target.collinear(detection):
            views.append((i, detection))
    return views


def calibrate_intrinsics(images: list[np.ndarray], camera: Camera, model: str = "standard") -> Intrinsics:
    """Intrinsics and distortion from images of the board (in several orientations and places in the image).

    ``model``: a key of :data:`DISTORTION_MODELS`. Raises ValueError with fewer than 3 usable images."""
    flags, kept = DISTORTION_MODELS[model]
    sizes = {image.shape[:2] for image in images}
    if len(sizes) != 1:
        raise ValueError(f"the images differ in size: {sorted(sizes)}")
    (h, w), = sizes
    views = detect_views(images, Target(camera.board), camera.min_corners)
    if len(views) < 3:
        raise ValueError(f"{len(views)} of {len(images)} images show >= camera.min_corners = {camera.min_corners} corners; need 3")
    objects = [d.object_points.astype(np.float32) for _, d in views]
    points = [d.image_points.astype(np.float32) for _, d in views]
    rms, matrix, distortion, _, _, _, _, per_view = cv2.calibrateCameraExtended(objects, points, (w, h), None, None, flags=flags)
    return Intrinsics(matrix, distortion.reshape(-1)[:kept] if kept else np.zeros(0), float(rms),
                      per_view.reshape(-1), [i for i, _ in views], (w, h))


@dataclass(frozen=True)
class CameraPlacement:
    """Result of :func:`locate_camera`: world_from_camera (4, 4), RMS reprojection error px, views and corners used."""

    world_from_camera: np.ndarray
    rms: float
    used: list[int]
    corners: int

    def config_update(self) -> dict:
        """The camera config fields this placement sets."""
        pose = pose_of(self.world_from_camera)
        return {"position": [float(v) for v in pose[:3]], "orientation": [float(v) for v in pose[3:]]}


def locate_camera(images: list[np.ndarray], platform_poses: np.ndarray, camera: Camera) -> CameraPlacement:
    """Where the camera sits on the frame, from images of the board with the platform at known poses (v, 6).

    Every corner is placed in the mechanism frame through its platform pose and ``camera.board``'s mount, and one PnP
    over all of them gives the camera pose (with the calibrated intrinsics of ``camera``)."""
    model, target = CameraModel(camera), Target(camera.board)
    views = detect_views(images, target, camera.min_corners)
    if not views:
        raise ValueError(f"no image shows >= camera.min_corners = {camera.min_corners} corners")
    world_points, image_points = [], []
    for i, detection in views:
        world_from_board = rigid(platform_poses[i][:3], platform_poses[i][3:]) @ model.platform_from_board
        homogeneous = np.hstack([detection.object_points, np.ones((detection.count, 1))])
        world_points.append((homogeneous @ world_from_board.T)[:, :3])
        image_points.append(detection.image_points)
    world, image = np.vstack(world_points), np.vstack(image_points)
    camera_from_world, rms = solve_pnp(world, image, model.matrix, model.distortion, planar=False)
    return CameraPlacement(invert(camera_from_world), rms, [i for i, _ in views], len(world))
