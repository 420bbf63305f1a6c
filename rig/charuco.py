"""The ChArUco target and the camera model: detection (OpenCV 5 objdetect API), PnP, and the rigid transforms that
turn the board pose seen by the camera into the platform pose in the mechanism frame.

Transforms are (4, 4) homogeneous matrices named ``a_from_b`` (they map coordinates in frame b to frame a). Frames and
conventions: see :mod:`cdpr_ti.config.camera`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cdpr_ti.config.camera import Board, Camera
from cdpr_ti.sim.geometry import euler_to_matrix, matrix_to_euler


def rigid(position, euler) -> np.ndarray:
    """(4, 4) transform from a position (3,) m and Z-Y-X Euler angles (3,) rad."""
    t = np.eye(4)
    t[:3, :3] = euler_to_matrix(np.asarray(euler, dtype=float))
    t[:3, 3] = position
    return t


def pose_of(transform: np.ndarray) -> np.ndarray:
    """(6,) position and Z-Y-X Euler angles of a (4, 4) transform (a pose in the convention of the whole project)."""
    return np.concatenate([transform[:3, 3], matrix_to_euler(transform[:3, :3])])


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform."""
    inv = np.eye(4)
    inv[:3, :3] = transform[:3, :3].T
    inv[:3, 3] = -transform[:3, :3].T @ transform[:3, 3]
    return inv


def rvec_tvec(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's (rvec (3, 1), tvec (3, 1)) of a (4, 4) transform."""
    return cv2.Rodrigues(transform[:3, :3])[0], transform[:3, 3].reshape(3, 1).copy()


def from_rvec_tvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """(4, 4) transform of OpenCV's rvec, tvec."""
    t = np.eye(4)
    t[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3))[0]
    t[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return t


@dataclass(frozen=True)
class Detection:
    """ChArUco corners found in one image: image_points (k, 2) px, object_points (k, 3) m in the board frame
    (origin at the chessboard centre), ids (k,)."""

    image_points: np.ndarray
    object_points: np.ndarray
    ids: np.ndarray

    @property
    def count(self) -> int:
        return len(self.ids)


class Target:
    """A ChArUco board as OpenCV knows it, with its detector; geometry in metres, board frame centred."""

    def __init__(self, board: Board):
        self.config = board
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
        self.board = cv2.aruco.CharucoBoard(tuple(board.squares), board.square_length, board.marker_length, dictionary)
        self.board.setLegacyPattern(board.legacy_pattern)
        self.detector = cv2.aruco.CharucoDetector(self.board)
        width, height = board.size
        self.centre = np.array([width / 2, height / 2, 0.0])

    @property
    def corner_count(self) -> int:
        """ChArUco (inner chessboard) corners on the board."""
        return (self.config.squares[0] - 1) * (self.config.squares[1] - 1)

    def detect(self, gray: np.ndarray, roi: tuple[int, int, int, int] | None = None) -> Detection:
        """Find the board's corners in an 8-bit image (grey or BGR), or only inside ``roi`` = (x0, y0, x1, y1) px
        (image points still in full-image pixels); none found -> a Detection with count 0."""
        x0, y0, x1, y1 = roi if roi is not None else (0, 0, gray.shape[1], gray.shape[0])
        corners, ids, _, _ = self.detector.detectBoard(gray[y0:y1, x0:x1])
        if ids is None or len(ids) == 0:
            return Detection(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, dtype=int))
        obj, img = self.board.matchImagePoints(corners, ids)
        image_points = img.reshape(-1, 2).astype(float) + [x0, y0]
        return Detection(image_points, obj.reshape(-1, 3).astype(float) - self.centre, ids.reshape(-1))

    def search_window(self, detection: Detection, image_size: tuple[int, int]) -> tuple[int, int, int, int] | None:
        """Where to look for the board in the next frame: the detected corners' bounding box grown by half its size
        plus two squares' worth of pixels (at least 32 px) on each side (the outer markers, and motion between frames),
        clipped to the image; None when no corner was detected or the window leaves the image."""
        if detection.count == 0:
            return None
        low, high = detection.image_points.min(axis=0), detection.image_points.max(axis=0)
        squares = max(self.config.squares[0] - 2, self.config.squares[1] - 2, 1)
        pad = 0.5 * (high - low) + max(32.0, 2.0 * np.max(high - low) / squares)
        x0, y0 = np.maximum(np.floor(low - pad), 0).astype(int)
        x1, y1 = np.minimum(np.ceil(high + pad), image_size).astype(int)
        return (int(x0), int(y0), int(x1), int(y1)) if x1 > x0 and y1 > y0 else None

    def collinear(self, detection: Detection) -> bool:
        """Whether the detected corners lie on one line of the board (no pose can be solved from them)."""
        return bool(self.board.checkCharucoCornersCollinear(detection.ids.reshape(-1, 1).astype(np.int32)))

    def image(self, px_per_square: int, margin_squares: float = 0.5) -> tuple[np.ndarray, float, float]:
        """The printable board (uint8, white margin): (image, m per px, margin px); pixel (u, v) centre of the image
        lies at board-frame ((u + 0.5) s - m - w/2, (v + 0.5) s - m - h/2, 0), s = m per px, m = margin in m."""
        sx, sy = self.config.squares
        pattern = self.board.generateImage((sx * px_per_square, sy * px_per_square), marginSize=0)
        margin = round(margin_squares * px_per_square)
        image = cv2.copyMakeBorder(pattern, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
        return image, self.config.square_length / px_per_square, margin


@dataclass(frozen=True)
class BoardPose:
    """The board seen in one image: camera_from_board (4, 4), RMS reprojection error px, corners used."""

    camera_from_board: np.ndarray
    rms: float
    corners: int


def reprojection_rms(object_points, image_points, camera_from_object, camera_matrix, distortion) -> float:
    """RMS distance, px, between image points and the object points projected through the camera model."""
    rvec, tvec = rvec_tvec(camera_from_object)
    projected, _ = cv2.projectPoints(np.asarray(object_points, dtype=float), rvec, tvec, camera_matrix, distortion)
    return float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - image_points) ** 2, axis=1))))


def solve_pnp(object_points, image_points, camera_matrix, distortion, planar: bool) -> tuple[np.ndarray, float]:
    """camera_from_object (4, 4) and its RMS reprojection error, px: IPPE for a planar object (all z = 0), SQPnP else,
    refined by Levenberg-Marquardt. object_points (k, 3) m, image_points (k, 2) px, k >= 4."""
    obj = np.ascontiguousarray(object_points, dtype=float).reshape(-1, 1, 3)
    img = np.ascontiguousarray(image_points, dtype=float).reshape(-1, 1, 2)
    flag = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera_matrix, distortion, flags=flag)
    if not ok:
        raise ValueError("solvePnP found no pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera_matrix, distortion, rvec, tvec)
    transform = from_rvec_tvec(rvec, tvec)
    return transform, reprojection_rms(object_points, image_points, transform, camera_matrix, distortion)


class CameraModel:
    """Intrinsics, distortion and the two transforms of the config: board pose in the camera <-> platform pose."""

    def __init__(self, camera: Camera):
        (fx, fy), (cx, cy) = camera.focal_length, camera.principal_point
        self.matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.distortion = np.asarray(camera.distortion, dtype=float)
        self.image_size = tuple(camera.image_size)
        self.world_from_camera = rigid(camera.position, camera.orientation)
        self.platform_from_board = rigid(camera.board.position, camera.board.orientation)

    def board_pose(self, detection: Detection) -> BoardPose:
        """The board's pose in the camera from its detected corners (needs >= 4)."""
        transform, rms = solve_pnp(detection.object_points, detection.image_points, self.matrix, self.distortion, True)
        return BoardPose(transform, rms, detection.count)

    def platform_pose(self, camera_from_board: np.ndarray) -> np.ndarray:
        """(6,) platform pose in the mechanism frame from the board's pose in the camera."""
        return pose_of(self.world_from_camera @ camera_from_board @ invert(self.platform_from_board))

    def camera_from_board(self, platform_pose: np.ndarray) -> np.ndarray:
        """(4, 4) board pose in the camera for a platform pose (6,) in the mechanism frame (the inverse of the above)."""
        world_from_platform = rigid(platform_pose[:3], platform_pose[3:])
        return invert(self.world_from_camera) @ world_from_platform @ self.platform_from_board
