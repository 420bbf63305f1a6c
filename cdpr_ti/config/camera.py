"""The ``camera`` section of the rig configuration: a monocular camera on the frame, a ChArUco board on the platform.

Frames: the camera frame is OpenCV's (x right, y down in the image, z along the optical axis); the board frame has its
origin at the centre of the board's chessboard, x along ``squares[0]``, y along ``squares[1]`` (down the printed
image), z into the board (away from its printed side). Transforms are given as a position (m) and Z-Y-X Euler angles
(rad, ``R = Rz(gamma) Ry(beta) Rx(alpha)``): the camera in the mechanism (world) frame, the board in the platform frame.

Default mount (docs/camera.md): the camera on the base of the frame below Pos0, looking up, and the board on the
underside of the platform's plate, so that the horizontal motions the agents make move the board across the image at
an almost constant distance.
"""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import Field, model_validator

from cdpr_ti.config.schema import NonNegative, Positive, Section, Vec3

# Markers in each predefined ArUco dictionary of OpenCV (the DICT_nXn_count ones name their count).
_FIXED_DICTIONARIES = {
    "DICT_ARUCO_ORIGINAL": 1024,
    "DICT_APRILTAG_16h5": 30,
    "DICT_APRILTAG_25h9": 35,
    "DICT_APRILTAG_36h10": 2320,
    "DICT_APRILTAG_36h11": 587,
    "DICT_ARUCO_MIP_36h12": 250,
}


def dictionary_size(name: str) -> int | None:
    """Markers in the OpenCV dictionary ``name`` (e.g. ``DICT_4X4_50`` -> 50); None if it is not one."""
    match = re.fullmatch(r"DICT_([4-7])X\1_(50|100|250|1000)", name)
    return int(match.group(2)) if match else _FIXED_DICTIONARIES.get(name)


class Board(Section):
    """The ChArUco board fixed on the platform."""

    squares: Annotated[list[Annotated[int, Field(ge=3, le=64)]], Field(min_length=2, max_length=2)] = Field(
        [6, 4], description="Chessboard squares along the board's x and y (columns, rows)."
    )
    square_length: Positive = Field(0.045, description="Edge of one chessboard square, m.")
    marker_length: Positive = Field(0.034, description="Edge of one ArUco marker (inside a white square), m.")
    dictionary: str = Field("DICT_4X4_50", description="OpenCV ArUco dictionary, e.g. DICT_4X4_50, DICT_5X5_100.")
    legacy_pattern: bool = Field(
        False, description="Boards printed by OpenCV < 4.6 (or calib.io) with an even row count: the old pattern."
    )
    position: Vec3 = Field([0.0, 0.0, 0.0], description="Board centre in the platform frame, m.")
    orientation: Vec3 = Field(
        [0.0, 0.0, 0.0], description="Board axes in the platform frame, Z-Y-X Euler angles, rad (0: board z = platform z)."
    )

    @model_validator(mode="after")
    def _consistent(self) -> Board:
        if not self.marker_length < self.square_length:
            raise ValueError(
                f"board.marker_length ({self.marker_length} m) must be below board.square_length ({self.square_length} m)"
            )
        size = dictionary_size(self.dictionary)
        if size is None:
            raise ValueError(
                f"board.dictionary {self.dictionary!r} is not an OpenCV dictionary; use DICT_nXn_count "
                f"(n 4-7, count 50/100/250/1000) or one of {', '.join(_FIXED_DICTIONARIES)}"
            )
        needed = self.squares[0] * self.squares[1] // 2
        if needed > size:
            raise ValueError(f"board.squares {self.squares} needs {needed} markers but {self.dictionary} has {size}")
        return self

    @property
    def size(self) -> tuple[float, float]:
        """Width and height of the chessboard, m."""
        return self.squares[0] * self.square_length, self.squares[1] * self.square_length


class SyntheticCamera(Section):
    """The digital twin's camera: frames rendered from the simulated pose with the camera model above."""

    fps: Annotated[float, Field(gt=0, le=1000)] = Field(30.0, description="Frame rate, 1/s (paper: 30).")
    latency: NonNegative = Field(0.0, description="Delay from the pose a frame shows to the frame being served, s.")
    blur_sigma: NonNegative = Field(0.0, description="Gaussian blur of each frame (defocus, motion), px; 0: none.")
    noise_sigma: NonNegative = Field(0.0, description="Gaussian pixel noise, grey levels of 255; 0: none.")
    background: Annotated[int, Field(ge=0, le=255)] = Field(90, description="Grey level around the board.")
    jpeg_quality: Annotated[int, Field(ge=10, le=100)] = Field(90, description="JPEG quality of the served frames.")
    port: Annotated[int, Field(ge=0, le=65535)] = Field(0, description="TCP port on 127.0.0.1 (0: any free port).")
    seed: int = Field(0, description="Seed of the pixel noise.")


class Camera(Section):
    """A monocular camera fixed on the frame that measures the platform pose from the board (issue 14)."""

    source: str = Field(
        "0", description="What cv2.VideoCapture opens: a device index ('0'), a URL (http://..., rtsp://...) or a video file."
    )
    image_size: Annotated[list[Annotated[int, Field(ge=16, le=16384)]], Field(min_length=2, max_length=2)] = Field(
        [1280, 1024], description="Frame width and height, px."
    )
    focal_length: Annotated[list[Positive], Field(min_length=2, max_length=2)] = Field(
        [560.0, 560.0], description="fx, fy, px (from calibrate-camera)."
    )
    principal_point: Annotated[list[float], Field(min_length=2, max_length=2)] = Field(
        [640.0, 512.0], description="cx, cy, px (from calibrate-camera)."
    )
    distortion: list[float] = Field(
        [], description="OpenCV distortion coefficients k1 k2 p1 p2 [k3 ...]: 0, 4, 5, 8, 12 or 14 values (from calibrate-camera)."
    )
    position: Vec3 = Field([0.0, 0.0, 0.0], description="Camera centre in the mechanism frame, m (from locate-camera).")
    orientation: Vec3 = Field(
        [0.0, 0.0, 0.0],
        description="Camera axes (x right, y down, z optical axis) in the mechanism frame, Z-Y-X Euler angles, rad "
        "(0: looking up along +z; from locate-camera).",
    )
    min_corners: Annotated[int, Field(ge=4)] = Field(8, description="Frames with fewer ChArUco corners are rejected.")
    max_reprojection_error: Positive = Field(1.0, description="Frames whose PnP fit has a larger RMS error are rejected, px.")
    max_pose_age: Positive = Field(
        0.1, description="A pose older than this (since its capture) counts as lost: the rig stops on it, s."
    )
    capture_latency: NonNegative = Field(
        0.0, description="Delay from exposure to a frame being read, subtracted from its read time to give t_capture, s."
    )
    detector_threads: Annotated[int, Field(ge=1, le=64)] = Field(
        1, description="OpenCV threads (cv2.setNumThreads, process-wide) used by detection."
    )
    board: Board = Field(default_factory=Board)
    synthetic: SyntheticCamera = Field(default_factory=SyntheticCamera)

    @model_validator(mode="after")
    def _consistent(self) -> Camera:
        if len(self.distortion) not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"camera.distortion has {len(self.distortion)} values; OpenCV takes 0, 4, 5, 8, 12 or 14")
        (w, h), (cx, cy) = self.image_size, self.principal_point
        if not (0 <= cx <= w and 0 <= cy <= h):
            raise ValueError(f"camera.principal_point {self.principal_point} must lie inside the image {w} x {h} px")
        return self
