"""The camera pose source: frames from ``cv2.VideoCapture``, the ChArUco board found in them, the platform pose out.

Two threads, so that neither a slow frame nor a slow stream ever blocks the control loop (OpenCV releases the GIL
while it reads and detects): the *reader* keeps only the newest frame and stamps it ``time.monotonic() -
camera.capture_latency`` when it arrives; the *detector* turns the newest frame into a pose, searching first near
where it last saw the board (the whole frame when that fails). A frame is rejected when it shows fewer than
``camera.min_corners`` corners, its corners lie on one line, or the PnP fit's RMS reprojection error exceeds
``camera.max_reprojection_error`` px. :meth:`CameraPoseSource.latest` returns the newest accepted pose with its capture
time (the :class:`rig.pose.PoseSource` contract); once it is older than ``camera.max_pose_age`` s the pose counts as
lost: the rig's safety check stops on that age (it applies ``camera.max_pose_age`` to the camera), and
:attr:`CameraPoseSource.lost_reason` says why no newer pose came.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from pathlib import Path

import cv2

from cdpr_ti.config.camera import Camera
from rig.charuco import CameraModel, Target
from rig.errors import DeviceError
from rig.pose import PoseSample


def open_capture(source: str) -> cv2.VideoCapture:
    """``cv2.VideoCapture`` of a device index ("0"), a URL or a video file; raises DeviceError if it does not open."""
    capture = cv2.VideoCapture(int(source)) if source.isdigit() else cv2.VideoCapture(source)
    if not capture.isOpened():
        capture.release()
        raise DeviceError(f"camera.source {source!r}: cv2.VideoCapture cannot open it")
    return capture


class CameraPoseSource:
    """:class:`rig.pose.PoseSource` measuring the platform pose with the configured camera and board."""

    def __init__(self, camera: Camera):
        self.camera = camera
        self.model = CameraModel(camera)
        self.target = Target(camera.board)
        self.rejected: Counter[str] = Counter()  # why frames were rejected, by reason
        self.frames = 0  # frames read
        self.accepted = 0
        self._capture: cv2.VideoCapture | None = None
        self._frame = None  # (image, t_capture) not yet detected
        self._window: tuple[int, int, int, int] | None = None  # where the board was last seen, px
        self._sample: PoseSample | None = None
        self._why = "no frame yet"
        self._ended = False  # the source delivers no more frames
        self._finished = False  # ... and the detector has measured the last one
        self._new_frame = threading.Condition()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def open(self) -> None:
        """Open the video source and start reading and detecting; raises DeviceError if the source does not open."""
        cv2.setNumThreads(self.camera.detector_threads)
        self._capture = open_capture(self.camera.source)
        paced = Path(self.camera.source).is_file()
        fps = self._capture.get(cv2.CAP_PROP_FPS) if paced else 0.0
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._read_loop, args=(1.0 / fps if fps > 0 else 0.0,), name="camera-read", daemon=True),
            threading.Thread(target=self._detect_loop, name="camera-detect", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def latest(self) -> PoseSample | None:
        """The newest accepted pose (None before the first); never blocks. Its age is the caller's to judge."""
        return self._sample

    @property
    def lost_reason(self) -> str:
        """Why the pose counts as lost now (no pose yet, or the newest is older than ``camera.max_pose_age``); ''
        while it is current."""
        sample = self._sample
        if sample is not None and time.monotonic() - sample.t_capture <= self.camera.max_pose_age:
            return ""
        age = "no pose yet" if sample is None else (
            f"last pose {time.monotonic() - sample.t_capture:.3f} s old > camera.max_pose_age {self.camera.max_pose_age} s")
        return f"camera pose lost ({age}): {self._why or 'no new frame'}"

    @property
    def finished(self) -> bool:
        """Whether the source has ended (a video file played to its end, a stream closed) and every frame is measured."""
        return self._finished

    def close(self) -> None:
        """Stop both threads and release the video source; safe to call twice."""
        self._stop.set()
        with self._new_frame:
            self._new_frame.notify_all()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads = []
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def _read_loop(self, pace: float) -> None:
        """Read frames as they come (a video file at its own frame rate), keep only the newest."""
        next_time = time.monotonic()
        while not self._stop.is_set():
            ok, image = self._capture.read()
            t_capture = time.monotonic() - self.camera.capture_latency
            with self._new_frame:
                if not ok:
                    self._ended, self._why = True, f"camera.source {self.camera.source!r} delivers no more frames"
                    self._new_frame.notify_all()
                    return
                self.frames += 1
                self._frame = (image, t_capture)
                self._new_frame.notify_all()
            if pace:
                next_time += pace
                self._stop.wait(max(0.0, next_time - time.monotonic()))

    def _detect_loop(self) -> None:
        """Turn the newest frame into a pose, or a reason to reject it."""
        while True:
            with self._new_frame:
                self._new_frame.wait_for(lambda: self._frame is not None or self._ended or self._stop.is_set())
                if self._stop.is_set() or self._frame is None:
                    self._finished = self._ended
                    return
                (image, t_capture), self._frame = self._frame, None
            try:
                self._measure(image, t_capture)
            except Exception as e:  # noqa: BLE001 (any failure: the pose goes stale and the rig stops with this reason)
                self._why = f"the detector failed: {type(e).__name__}: {e}"
                return

    def _measure(self, image, t_capture: float) -> None:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        detection = self.target.detect(gray, self._window) if self._window is not None else None
        if detection is None or detection.count < self.camera.min_corners:
            detection = self.target.detect(gray)
        self._window = self.target.search_window(detection, self.model.image_size)
        if detection.count < self.camera.min_corners:
            return self._reject("too few corners", f"{detection.count} board corners < camera.min_corners {self.camera.min_corners}")
        if self.target.collinear(detection):
            return self._reject("collinear corners", f"the {detection.count} corners seen lie on one line")
        try:
            board = self.model.board_pose(detection)
        except (ValueError, cv2.error) as e:
            return self._reject("no PnP solution", str(e))
        if board.rms > self.camera.max_reprojection_error:
            return self._reject(
                "reprojection error",
                f"reprojection RMS {board.rms:.2f} px > camera.max_reprojection_error {self.camera.max_reprojection_error} px",
            )
        self._sample = PoseSample(self.model.platform_pose(board.camera_from_board), t_capture)
        self.accepted += 1
        self._why = ""

    def _reject(self, kind: str, why: str) -> None:
        self.rejected[kind] += 1
        self._why = f"last frame rejected: {why}"
