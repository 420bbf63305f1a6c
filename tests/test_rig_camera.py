"""The camera pose source against the twin's camera over a real port (MJPEG over HTTP on 127.0.0.1) and a video file:
poses against the pose the frames were rendered from, rejection of bad frames, and a lost board."""

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from cdpr_ti.config.camera import Camera, SyntheticCamera
from rig.camera import CameraPoseSource
from rig.errors import DeviceError
from rig.synthetic_camera import FrameRenderer
from rig.synthetic_camera import SyntheticCamera as TwinCamera

POSE = np.array([0.12, -0.25, 0.76, 0.08, -0.12, 0.3])


def wait_for(condition, timeout: float = 20.0, step: float = 0.005):
    """Poll ``condition()`` until it returns something truthy (returned) or ``timeout`` s pass (None)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        time.sleep(step)
    return None


@pytest.fixture
def twin_camera():
    """A served synthetic camera (20 fps, slight blur and noise) showing POSE, and a camera config reading it."""
    camera = Camera(synthetic=SyntheticCamera(fps=20.0, blur_sigma=0.5, noise_sigma=2.0), max_pose_age=0.3)
    twin = TwinCamera(camera, POSE)
    url = twin.start()
    yield twin, camera.model_copy(update={"source": url})
    twin.stop()


def assert_close_pose(measured: np.ndarray, truth: np.ndarray) -> None:
    assert np.linalg.norm(measured[:3] - truth[:3]) < 2e-3  # m
    assert np.abs(measured[3:] - truth[3:]).max() < np.radians(0.3)


def assert_reaches(source: CameraPoseSource, pose: np.ndarray) -> None:
    """The source soon reports a pose within 1 cm of ``pose`` (frames of the old pose may still be on their way),
    and then that pose is accurate."""
    sample = wait_for(lambda: (s := source.latest()) is not None and np.linalg.norm(s.pose[:3] - pose[:3]) < 0.01 and s)
    assert sample is not None, source.lost_reason
    assert_close_pose(sample.pose, pose)


def test_pose_source_measures_the_twin_camera(twin_camera):
    twin, camera = twin_camera
    source = CameraPoseSource(camera)
    source.open()
    try:
        sample = wait_for(source.latest)
        assert sample is not None, source.lost_reason
        assert_close_pose(sample.pose, POSE)
        assert sample.t_capture <= time.monotonic()
        moved = POSE + np.array([-0.3, 0.4, 0.02, -0.1, 0.2, -0.5])
        twin.set_pose(moved)
        assert_reaches(source, moved)
    finally:
        source.close()
        source.close()
    assert source.accepted >= 2


@pytest.mark.parametrize("how", ["out of view", "occluded"])
def test_lost_board_is_reported_once_the_last_pose_is_older_than_max_pose_age(twin_camera, how):
    """Once the board is gone no newer pose comes; when the newest is older than camera.max_pose_age (the age at
    which the rig stops) the source reports the pose lost, with the reason; a returning board gives poses again."""
    twin, camera = twin_camera
    source = CameraPoseSource(camera)
    source.open()
    try:
        assert wait_for(lambda: source.latest() is not None and not source.lost_reason), source.lost_reason
        if how == "out of view":
            twin.set_pose(POSE + [3.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # 3 m aside: far outside the image
        else:
            twin.occlude((0, 0, *camera.image_size))
        assert wait_for(lambda: source.lost_reason)
        last = source.latest()
        assert time.monotonic() - last.t_capture > camera.max_pose_age
        assert "camera pose lost" in source.lost_reason and "0 board corners" in source.lost_reason
        for _ in range(3):  # frames keep coming without the board: no newer pose comes
            frames = source.frames
            assert wait_for(lambda before=frames: source.frames > before)
            assert source.latest() is last and source.lost_reason
        assert source.rejected["too few corners"] >= 3
        twin.set_pose(POSE)
        twin.occlude(None)
        assert wait_for(lambda: source.latest() is not last and not source.lost_reason), source.lost_reason
        assert_close_pose(source.latest().pose, POSE)
    finally:
        source.close()


def test_frames_with_a_large_reprojection_error_are_rejected():
    """Frames through a strongly distorting lens, measured with a camera model that ignores it: the PnP fit leaves a
    large error, so the frames are rejected and no pose is reported."""
    lens = Camera(distortion=[-0.35, 0.12, 0.0, 0.0, 0.0], synthetic=SyntheticCamera(fps=20.0))
    twin = TwinCamera(lens, np.array([0.45, 0.3, 0.75, 0.2, 0.2, 0.0]))
    url = twin.start()
    source = CameraPoseSource(Camera(source=url, max_reprojection_error=0.5))
    source.open()
    try:
        assert wait_for(lambda: source.rejected["reprojection error"] >= 3)
        assert source.latest() is None
        assert source.accepted == 0
        assert "reprojection RMS" in source.lost_reason
    finally:
        source.close()
        twin.stop()


def test_video_file_source(tmp_path: Path):
    """A recorded video (MJPG .avi) read as camera.source: each frame's pose, in the order recorded."""
    camera = Camera()
    renderer = FrameRenderer(camera)
    poses = [POSE + [0.01 * k, 0.0, 0.0, 0.0, 0.0, 0.0] for k in range(10)]
    path = tmp_path / "board.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, tuple(camera.image_size), isColor=False)
    for pose in poses:
        writer.write(renderer.render(pose))
    writer.release()
    source = CameraPoseSource(camera.model_copy(update={"source": str(path)}))
    source.open()
    try:
        assert wait_for(lambda: source.finished)
        assert source.frames == 10
        assert_close_pose(source.latest().pose, poses[-1])
    finally:
        source.close()


def test_source_that_does_not_open_is_a_device_error(tmp_path: Path):
    source = CameraPoseSource(Camera(source=str(tmp_path / "missing.avi")))
    with pytest.raises(DeviceError, match="camera.source"):
        source.open()
    source.close()
    assert source.latest() is None


def test_camera_follows_the_twins_pose_server():
    """The camera twin as `rig camera-twin` runs it: frames rendered from the poses a twin pose server publishes over
    TCP, read back over HTTP by the camera pose source."""
    from rig.pose import PoseSample
    from rig.twin_pose import PoseServer, TwinPoseSource

    server = PoseServer()
    poses = TwinPoseSource(server.url)
    poses.open()

    def publish(pose):  # until the client has it (the server sends only to clients connected by then)
        return wait_for(lambda: (server.publish(PoseSample(pose, time.monotonic())), poses.latest())[1], step=0.02)

    assert publish(POSE) is not None
    camera = Camera(synthetic=SyntheticCamera(fps=20.0))
    twin = TwinCamera(camera, follow=poses)
    source = CameraPoseSource(camera.model_copy(update={"source": twin.start()}))
    source.open()
    try:
        moved = POSE + np.array([0.2, 0.1, 0.0, 0.0, 0.1, 0.0])
        assert_close_pose(wait_for(source.latest).pose, POSE)
        publish(moved)
        assert_reaches(source, moved)
    finally:
        source.close()
        twin.stop()
        poses.close()
        server.close()


@pytest.mark.slow
def test_board_out_of_view_during_a_drive_ends_in_the_rigs_controlled_stop(tmp_path):
    """`rig drive` through the camera against the twin, the camera in a process of its own (`rig camera-twin`,
    following the twin's pose server): at driving tick 12 the twin's platform pose jumps 3 m aside (fault
    pose_jump), the board leaves the image, and the drive stops on the stale camera pose within max_pose_age
    (+ a few periods of camera pipeline) of the fault."""
    import os
    import subprocess
    import sys

    from test_rig_loop import ZeroPolicy, rig_config

    from cdpr_ti.apps.drive_quality import drive_config
    from cdpr_ti.config import load_config, to_toml
    from rig.drive import drive_agent
    from rig.safety import State
    from rig.twin import Twin

    max_age, after, period = 0.3, 12, 0.025  # s (generous: a loaded CI machine), driving ticks, s
    cfg = rig_config(tmp_path, **{"rig.twin.fault.kind": "pose_jump", "rig.twin.fault.after": after,
                                  "rig.twin.fault.magnitude": 3.0, "rig.camera.max_pose_age": max_age})
    twin = Twin(cfg).start()
    (tmp_path / "driver.toml").write_text(to_toml(twin.client_config()))
    camera = subprocess.Popen(
        [sys.executable, "-c", "from cli.main import app; app()", "rig", "camera-twin", "--config",
         str(tmp_path / "driver.toml"), "--write-config", str(tmp_path / "camera.toml")],
        cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
    )
    try:
        assert wait_for(lambda: (tmp_path / "camera.toml").is_file() or camera.poll() is not None, timeout=120)
        assert camera.poll() is None, camera.stdout.read().decode()
        driver = drive_config(load_config(path=tmp_path / "camera.toml"))
        assert driver.rig.pose_source == "camera"
        outcome = drive_agent(driver, ZeroPolicy(), "test", tmp_path / "run")
    finally:
        camera.terminate()
        camera.wait(timeout=10)
        twin.close()
    fault = outcome.result.fault
    assert outcome.result.state is State.FAULT and fault.kind == "stale", fault
    assert "pose is stale" in fault.reason
    jumped = int(np.ceil((twin.fault_injected_at - outcome.result.t0) / period))
    assert jumped < fault.period <= jumped + int(np.ceil(max_age / period)) + 4, (jumped, fault.period)
