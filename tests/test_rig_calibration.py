"""Camera geometry, rendering and calibration (issue 14), checked against independent references: hand-derived
transforms, cv2.projectPoints of the true pose, and the known intrinsics and camera placement the views were rendered
with."""

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from cdpr_ti.config.camera import Board, Camera, SyntheticCamera
from rig.calibration import calibrate_intrinsics, locate_camera
from rig.charuco import CameraModel, Target, pose_of, rvec_tvec
from rig.synthetic_camera import FrameRenderer

POS0 = np.array([0.0, 0.0, 0.75, 0.0, 0.0, 0.0])


def test_board_pose_of_the_default_mount_by_hand():
    """Camera at the origin looking up (+z), board centred under the plate: the board sits at the platform position in
    the camera, axes aligned; a yaw of the platform turns the board about the optical axis."""
    model = CameraModel(Camera())
    t = model.camera_from_board(np.array([0.1, -0.2, 0.75, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(t, [[1, 0, 0, 0.1], [0, 1, 0, -0.2], [0, 0, 1, 0.75], [0, 0, 0, 1]], atol=1e-12)
    yaw = 0.3
    t = model.camera_from_board(np.array([0.0, 0.0, 0.75, 0.0, 0.0, yaw]))
    c, s = np.cos(yaw), np.sin(yaw)
    np.testing.assert_allclose(t[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)


def test_camera_looking_down_from_above_by_hand():
    """A camera 2 m up looking down (rotated pi about x: y and z flip) sees the platform at Pos0 1.25 m ahead, and a
    platform 0.1 m toward +y appears toward -y of the camera."""
    camera = Camera(position=[0.0, 0.0, 2.0], orientation=[np.pi, 0.0, 0.0],
                    board=Board(orientation=[np.pi, 0.0, 0.0]))  # board turned to face up, toward the camera
    model = CameraModel(camera)
    t = model.camera_from_board(np.array([0.0, 0.1, 0.75, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(t[:3, 3], [0.0, -0.1, 1.25], atol=1e-12)
    np.testing.assert_allclose(t[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(pose_of(np.linalg.inv(model.world_from_camera) @ model.world_from_camera), 0, atol=1e-12)


@pytest.mark.parametrize("distortion", [[], [-0.25, 0.08, 0.001, -0.0005, 0.0]])
def test_rendered_corners_lie_where_opencv_projects_them(distortion):
    """The renderer's homography (and, with distortion, its remap) against cv2.projectPoints of the true board pose."""
    camera = Camera(distortion=distortion)
    renderer, target, model = FrameRenderer(camera), Target(camera.board), CameraModel(camera)
    for pose in ([0.0, 0.0, 0.75, 0.0, 0.0, 0.0], [0.35, -0.3, 0.78, 0.25, -0.2, 0.3]):
        detection = target.detect(renderer.render(np.array(pose)))
        assert detection.count == target.corner_count
        rvec, tvec = rvec_tvec(model.camera_from_board(np.array(pose)))
        projected, _ = cv2.projectPoints(detection.object_points, rvec, tvec, model.matrix, model.distortion)
        error = np.linalg.norm(projected.reshape(-1, 2) - detection.image_points, axis=1)
        assert np.abs(np.mean(projected.reshape(-1, 2) - detection.image_points, axis=0)).max() < 0.05  # no bias, px
        assert error.max() < 0.3  # px


def calibration_views(truth: Camera, count: int, seed: int) -> list[np.ndarray]:
    """Board images for calibration: the board held 0.4-0.6 m in front of the camera (camera at the origin, board mount
    the identity, so a 'platform pose' is the board pose in the camera), spread over the image, tilted up to 0.5 rad."""
    rng = np.random.default_rng(seed)
    renderer = FrameRenderer(truth, reference_pose=(0.0, 0.0, 0.5, 0.0, 0.0, 0.0))
    images = []
    for _ in range(count):
        depth = rng.uniform(0.4, 0.6)
        pose = [rng.uniform(-0.35, 0.35) * depth, rng.uniform(-0.3, 0.3) * depth, depth, *rng.uniform(-0.5, 0.5, 3)]
        images.append(renderer.render(np.array(pose), rng))
    return images


def test_calibration_recovers_known_intrinsics():
    """12 noisy, blurred views of a wide-angle lens with barrel distortion: focal lengths within 1 %, principal point
    within 4 px, distortion k1 within 0.02, RMS reprojection error below 0.5 px."""
    truth = Camera(focal_length=[580.0, 575.0], principal_point=[652.0, 498.0], distortion=[-0.25, 0.08, 0.001, -0.0005, 0.0],
                   synthetic=SyntheticCamera(noise_sigma=3.0, blur_sigma=0.7))
    result = calibrate_intrinsics(calibration_views(truth, 12, seed=0), Camera(), model="standard")
    k = result.camera_matrix
    assert len(result.used) == 12
    np.testing.assert_allclose([k[0, 0], k[1, 1]], truth.focal_length, rtol=0.01)
    np.testing.assert_allclose([k[0, 2], k[1, 2]], truth.principal_point, atol=4.0)
    assert abs(result.distortion[0] - truth.distortion[0]) < 0.02
    assert result.rms < 0.5
    update = result.config_update()
    assert Camera(**update).focal_length == update["focal_length"]  # writes a valid camera section


def test_calibration_needs_three_usable_views():
    blank = [np.full((1024, 1280), 90, np.uint8)] * 4
    with pytest.raises(ValueError, match="need 3"):
        calibrate_intrinsics(blank, Camera())


def test_locate_camera_recovers_the_camera_on_the_frame():
    """The camera really sits 12 mm, -8 mm, 20 mm off the origin, tilted by 0.02 / -0.015 / 0.3 rad; views at Pos0 and
    five surveyed offsets; the config starts from the nominal place. Position within 2 mm, orientation within 0.1 deg."""
    truth = Camera(position=[0.012, -0.008, 0.02], orientation=[0.02, -0.015, 0.3],
                   synthetic=SyntheticCamera(noise_sigma=3.0, blur_sigma=0.7))
    poses = POS0 + np.array([[0, 0, 0, 0, 0, 0], [0.2, 0, 0, 0, 0, 0], [0, 0.2, 0, 0, 0, 0], [-0.2, -0.1, 0.05, 0, 0, 0],
                             [0, 0, -0.05, 0.1, 0, 0], [0.1, 0.1, 0, 0, 0.1, 0.2]])
    renderer, rng = FrameRenderer(truth), np.random.default_rng(1)
    images = [renderer.render(p, rng) for p in poses]
    placement = locate_camera(images, poses, Camera())
    assert placement.used == list(range(6))
    found, true = placement.world_from_camera, CameraModel(truth).world_from_camera
    assert np.linalg.norm(found[:3, 3] - true[:3, 3]) < 2e-3
    angle = np.arccos(np.clip((np.trace(found[:3, :3].T @ true[:3, :3]) - 1) / 2, -1, 1))
    assert np.degrees(angle) < 0.1
    assert placement.rms < 0.5


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"distortion": [0.1, 0.2, 0.3]}, "camera.distortion has 3 values"),
        ({"principal_point": [2000.0, 500.0]}, "must lie inside the image"),
        ({"board": {"marker_length": 0.05}}, "board.marker_length"),
        ({"board": {"dictionary": "DICT_9X9_50"}}, "is not an OpenCV dictionary"),
        ({"board": {"squares": [12, 10], "dictionary": "DICT_4X4_50"}}, "needs 60 markers"),
    ],
)
def test_bad_camera_config_names_the_field(fields, message):
    with pytest.raises(ValidationError, match=message):
        Camera(**fields)


def camera_cli():
    """A local `rig` command group with the camera commands registered, as cli/rig.py does."""
    import typer

    from cli.rig_camera import register

    app, rig = typer.Typer(), typer.Typer()
    app.add_typer(rig, name="rig")
    register(rig)
    return app


def invoke(*args):
    from typer.testing import CliRunner

    return CliRunner().invoke(camera_cli(), ["rig", *args], env={"COLUMNS": "200"})


def read_fragment(path) -> Camera:
    import tomllib

    return Camera(**tomllib.loads(path.read_text())["rig"]["camera"])


def test_board_command_writes_the_board_at_print_scale(tmp_path):
    result = invoke("board", "-o", str(tmp_path / "board.png"), "--dpi", "200")
    assert result.exit_code == 0, result.output
    image = cv2.imread(str(tmp_path / "board.png"), cv2.IMREAD_GRAYSCALE)
    px = 0.045 / 0.0254 * 200  # px per 45 mm square at 200 dpi
    detection = Target(Board()).detect(image)
    assert detection.count == 15
    spacing = np.linalg.norm(np.diff(detection.image_points[:5], axis=0), axis=1)  # first row of inner corners
    np.testing.assert_allclose(spacing, round(px), atol=0.5)
    assert "270.0 x 180.0 mm" in result.output


def test_calibrate_camera_command_writes_the_intrinsics(tmp_path):
    truth = Camera(focal_length=[600.0, 600.0], principal_point=[630.0, 520.0], distortion=[-0.2, 0.05, 0.0, 0.0, 0.0])
    paths = []
    for i, image in enumerate(calibration_views(truth, 10, seed=3)):
        paths.append(tmp_path / f"view{i}.png")
        cv2.imwrite(str(paths[-1]), image)
    result = invoke("calibrate-camera", *map(str, paths), "-o", str(tmp_path / "intrinsics.toml"))
    assert result.exit_code == 0, result.output
    found = read_fragment(tmp_path / "intrinsics.toml")
    np.testing.assert_allclose(found.focal_length, truth.focal_length, rtol=0.01)
    np.testing.assert_allclose(found.principal_point, truth.principal_point, atol=4.0)
    assert "RMS reprojection error" in result.output


def test_locate_camera_command_writes_the_placement(tmp_path):
    truth = Camera(position=[0.01, 0.02, -0.01], orientation=[0.0, 0.01, -0.2])
    renderer = FrameRenderer(truth)
    rows = ["image,x,y,z,alpha,beta,gamma"]
    for i, offset in enumerate([[0, 0, 0], [0.15, 0, 0], [0, -0.15, 0], [0.1, 0.1, 0.05]]):
        pose = POS0 + [*offset, 0, 0, 0.1 * i]
        cv2.imwrite(str(tmp_path / f"at{i}.png"), renderer.render(pose))
        rows.append(f"at{i}.png," + ",".join(str(v) for v in pose))
    (tmp_path / "views.csv").write_text("\n".join(rows) + "\n")
    result = invoke("locate-camera", str(tmp_path / "views.csv"), "-o", str(tmp_path / "placement.toml"))
    assert result.exit_code == 0, result.output
    found = read_fragment(tmp_path / "placement.toml")
    np.testing.assert_allclose(found.position, truth.position, atol=2e-3)
    np.testing.assert_allclose(found.orientation, truth.orientation, atol=np.radians(0.1))


@pytest.mark.parametrize(
    "args, names",
    [
        (["calibrate-camera", "{tmp}/not_an_image.png"], "IMAGES"),
        (["calibrate-camera", "{tmp}/not_an_image.png", "--model", "fisheye"], "--model"),
        (["board", "--dpi", "10"], "--dpi"),
        (["locate-camera", "{tmp}/missing.csv"], "VIEWS"),
        (["board", "--set", "rig.camera.board.marker_length=0.09", "-o", "{tmp}/b.png"], "marker_length"),
    ],
)
def test_camera_commands_reject_bad_input_naming_it(tmp_path, args, names):
    (tmp_path / "not_an_image.png").write_text("hello")
    result = invoke(*[a.replace("{tmp}", str(tmp_path)) for a in args])
    assert result.exit_code == 2, result.output
    assert names in result.output
    assert "Traceback" not in result.output
