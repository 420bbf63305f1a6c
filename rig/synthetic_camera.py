"""The digital twin's camera: frames of the board rendered from a platform pose, served as an MJPEG stream.

:class:`FrameRenderer` draws what the configured camera would see: the printed board warped by the homography
``H = K [r1 r2 t] S`` of the camera model (``cv2.warpPerspective``), or, with lens distortion, remapped through the
distortion model (``cv2.remap``), then optional blur and pixel noise. :class:`SyntheticCamera` renders the pose set by
the twin at the configured frame rate, delays each frame by the configured latency and serves the frames as
``multipart/x-mixed-replace`` JPEGs over HTTP on 127.0.0.1, which ``cv2.VideoCapture(url)`` (FFmpeg backend) opens,
so the twin's frames go through the same :class:`rig.camera.CameraPoseSource` as a real camera's.
"""

from __future__ import annotations

import collections
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

from cdpr_ti.config.camera import Camera
from rig.charuco import CameraModel, Target
from rig.pose import PoseSource

BOUNDARY = b"frame"


class FrameRenderer:
    """Grey 8-bit frames (height, width) of the board seen by the configured camera, for platform poses (6,)."""

    def __init__(self, camera: Camera, reference_pose=(0.0, 0.0, 0.75, 0.0, 0.0, 0.0)):
        self.camera = camera
        self.model = CameraModel(camera)
        # The board drawn 4x finer, then area-averaged: each texel holds the mean of the print over its area.
        fine, metres_per_px, margin = Target(camera.board).image(4 * self._px_per_square(np.asarray(reference_pose, float)))
        self.texture = cv2.resize(fine, (fine.shape[1] // 4, fine.shape[0] // 4), interpolation=cv2.INTER_AREA)
        metres_per_px, margin = 4 * metres_per_px, margin / 4
        width, height = camera.board.size
        offset = 0.5 * metres_per_px - margin * metres_per_px
        self.board_from_texture = np.array(
            [[metres_per_px, 0.0, offset - width / 2], [0.0, metres_per_px, offset - height / 2], [0.0, 0.0, 1.0]]
        )
        w, h = self.model.image_size
        self.ideal_pixels = self._ideal_pixels(w, h) if np.any(self.model.distortion) else None
        self._noise = self._noise_fields(w, h, camera.synthetic) if camera.synthetic.noise_sigma > 0 else []

    @staticmethod
    def _noise_fields(w: int, h: int, synth) -> list[np.ndarray]:
        """Eight fields of Gaussian pixel noise (int16, grey levels), drawn once: each frame adds one picked at random
        (cheap enough for 30 fps; cv2.randn on a seeded RNG)."""
        cv2.setRNGSeed(synth.seed)
        fields = [np.empty((h, w), np.int16) for _ in range(8)]
        for field in fields:
            cv2.randn(field, 0.0, synth.noise_sigma)
        return fields

    def _px_per_square(self, reference_pose: np.ndarray) -> int:
        """Texture resolution: one texel per image pixel where the board is at the reference pose (a platform pose, e.g.
        Pos0), so that bilinear sampling neither aliases (finer textures would) nor blurs much (coarser ones would)."""
        depth = self.model.camera_from_board(reference_pose)[2, 3]
        return max(8, round(float(np.mean(self.model.matrix[[0, 1], [0, 1]])) * self.camera.board.square_length / depth))

    def _ideal_pixels(self, w: int, h: int) -> np.ndarray:
        """(3, h*w) homogeneous pinhole (undistorted) pixel coordinates of every pixel of the distorted image."""
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pixels = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6)
        ideal = cv2.undistortPoints(pixels, self.model.matrix, self.model.distortion, None, None, self.model.matrix, criteria)
        return np.vstack([ideal.reshape(-1, 2).T, np.ones(w * h)]).astype(np.float32)

    def homography(self, pose: np.ndarray) -> np.ndarray:
        """(3, 3) map from texture pixels to pinhole image pixels for a platform pose; raises if the board is not in
        front of the camera."""
        camera_from_board = self.model.camera_from_board(np.asarray(pose, dtype=float))
        width, height = self.camera.board.size
        corners = np.array([[sx * width / 2, sy * height / 2, 0.0, 1.0] for sx in (-1, 1) for sy in (-1, 1)])
        if np.any((camera_from_board @ corners.T)[2] <= 0):
            raise ValueError("the board is behind the camera")
        plane = camera_from_board[:3][:, [0, 1, 3]]
        return self.model.matrix @ plane @ self.board_from_texture

    def render(self, pose: np.ndarray | None, rng: np.random.Generator | None = None) -> np.ndarray:
        """The frame for a platform pose (None: no board in view), blurred and noised as configured (noise from rng)."""
        synth = self.camera.synthetic
        w, h = self.model.image_size
        background = float(synth.background)
        if pose is None:
            frame = np.full((h, w), synth.background, np.uint8)
        elif self.ideal_pixels is None:
            frame = cv2.warpPerspective(
                self.texture, self.homography(pose), (w, h), flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT, borderValue=background,
            )
        else:
            texture = np.linalg.inv(self.homography(pose)).astype(np.float32) @ self.ideal_pixels
            ahead = texture[2] > 0
            scale = np.where(ahead, 1.0 / np.where(ahead, texture[2], 1.0), 0.0)
            map_x = np.where(ahead, texture[0] * scale, -1.0).reshape(h, w).astype(np.float32)
            map_y = np.where(ahead, texture[1] * scale, -1.0).reshape(h, w).astype(np.float32)
            frame = cv2.remap(self.texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=background)
        if synth.blur_sigma > 0:
            frame = cv2.GaussianBlur(frame, (0, 0), synth.blur_sigma)
        if synth.noise_sigma > 0:
            rng = rng if rng is not None else np.random.default_rng(synth.seed)
            noisy = cv2.add(frame.astype(np.int16), self._noise[rng.integers(len(self._noise))])
            frame = np.clip(noisy, 0, 255, out=noisy).astype(np.uint8)
        return frame


class SyntheticCamera:
    """Renders the pose last given to :meth:`set_pose` at ``camera.synthetic.fps`` and serves the frames, each
    ``camera.synthetic.latency`` after the pose it shows, as an MJPEG stream on 127.0.0.1 (:meth:`start` returns the
    URL). ``pose``: the first pose shown; ``reference_pose``: where the texture resolution is set (Pos0). Thread-safe:
    the twin calls :meth:`set_pose` from its own thread. With ``follow`` (an open pose source, e.g. the twin's pose
    server), each frame shows that source's latest pose instead (none yet: no board in view)."""

    def __init__(self, camera: Camera, pose: np.ndarray | None = None, reference_pose=(0.0, 0.0, 0.75, 0.0, 0.0, 0.0),
                 follow: PoseSource | None = None):
        self.camera = camera
        self.renderer = FrameRenderer(camera, reference_pose)
        self.follow = follow
        self._pose = None if pose is None else np.asarray(pose, dtype=float).copy()
        self._occluder: tuple[int, int, int, int] | None = None
        self._lock = threading.Lock()
        self._frame_ready = threading.Condition()
        self._jpeg: bytes | None = None
        self._sequence = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._server: ThreadingHTTPServer | None = None
        self.frames_rendered = 0

    def set_pose(self, pose: np.ndarray | None) -> None:
        """The platform pose (6,) in the mechanism frame that the next frames show (None: board out of view)."""
        with self._lock:
            self._pose = None if pose is None else np.asarray(pose, dtype=float).copy()

    def occlude(self, box: tuple[int, int, int, int] | None) -> None:
        """Black out the image rectangle (x0, y0, x1, y1) px in the next frames (None: nothing in the way)."""
        with self._lock:
            self._occluder = box

    def start(self) -> str:
        """Start rendering and serving; returns the stream's URL."""
        camera = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):
                self.send_response(200)
                self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY.decode()}")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                camera._stream(self.wfile)

            def log_message(self, *args):
                pass

        self._server = ThreadingHTTPServer(("127.0.0.1", self.camera.synthetic.port), Handler)
        self._server.daemon_threads = True
        self._threads = [
            threading.Thread(target=self._server.serve_forever, name="synthetic-camera-http", daemon=True),
            threading.Thread(target=self._render_loop, name="synthetic-camera-render", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        return f"http://127.0.0.1:{self._server.server_address[1]}/stream.mjpg"

    def stop(self) -> None:
        """Stop serving (open streams end); safe to call twice."""
        self._stop.set()
        with self._frame_ready:
            self._frame_ready.notify_all()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads = []

    def _render_loop(self) -> None:
        synth = self.camera.synthetic
        period, rng = 1.0 / synth.fps, np.random.default_rng(synth.seed)
        pending: collections.deque[tuple[float, bytes]] = collections.deque()
        next_tick = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_tick:
                if self.follow is not None:
                    sample = self.follow.latest()
                    self.set_pose(None if sample is None else sample.pose)
                with self._lock:
                    pose, occluder = self._pose, self._occluder
                try:
                    frame = self.renderer.render(pose, rng)
                except ValueError:  # board behind the camera: nothing of it in view
                    frame = self.renderer.render(None, rng)
                if occluder is not None:
                    x0, y0, x1, y1 = occluder
                    frame[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = 0
                jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, synth.jpeg_quality])[1]
                pending.append((next_tick + synth.latency, jpeg.tobytes()))
                self.frames_rendered += 1
                next_tick += period * max(1, np.ceil((time.monotonic() - next_tick) / period))
            while pending and pending[0][0] <= time.monotonic():
                with self._frame_ready:
                    self._jpeg = pending.popleft()[1]
                    self._sequence += 1
                    self._frame_ready.notify_all()
            wake = min(next_tick, pending[0][0]) if pending else next_tick
            self._stop.wait(max(0.0, wake - time.monotonic()))

    def _stream(self, wfile) -> None:
        """Write every new frame to one client until it disconnects or the camera stops."""
        seen = 0
        while not self._stop.is_set():
            with self._frame_ready:
                self._frame_ready.wait_for(lambda last=seen: self._sequence != last or self._stop.is_set(), timeout=0.5)
                if self._sequence == seen:
                    continue
                seen, jpeg = self._sequence, self._jpeg
            header = b"--%s\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % (BOUNDARY, len(jpeg))
            try:
                wfile.write(header + jpeg + b"\r\n")
                wfile.flush()
            except (BrokenPipeError, ConnectionResetError):
                return
