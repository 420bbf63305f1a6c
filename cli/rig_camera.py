"""``cdpr-ti rig board | calibrate-camera | locate-camera``: the camera that measures the platform pose (issue 14).

Every command reads the camera section of the one configuration (``rig.camera``); the calibration commands print the
fields they determine and write them as a TOML fragment to merge into the rig's config file.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from cdpr_ti.atomic import atomic_write_bytes, atomic_write_text
from cdpr_ti.config.camera import Camera
from cli.common import (
    ConfigOpt,
    PresetOpt,
    SetOpt,
    check_output_path,
    fail,
    out,
    resolve,
)

POSE_COLUMNS = ("x", "y", "z", "alpha", "beta", "gamma")
OutputOpt = Annotated[Path | None, typer.Option("--output", "-o", help="Write the fields found as a TOML fragment (the table rig.camera) to merge into the rig config.")]


def camera_section(preset: str | None, config: Path | None, overrides: list[str] | None) -> Camera:
    """The resolved ``rig.camera`` section."""
    return resolve(preset, config, overrides).rig.camera


def write_fragment(path: Path, fields: dict) -> None:
    """Write ``fields`` as the TOML table [rig.camera] (values: numbers and lists of numbers), atomically."""
    atomic_write_text(path, "[rig.camera]\n" + "".join(f"{key} = {json.dumps(value)}\n" for key, value in fields.items()))
    out.print(f"wrote {escape(str(path))} (merge into the rig's config file)")


def read_images(paths: list[Path], option: str) -> list[np.ndarray]:
    """Grey images from files; a file that is not an image ends the command naming it."""
    images = []
    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            fail([(option, f"{path}: not a readable image file")])
        images.append(image)
    return images


def board(
    output: Annotated[Path, typer.Option("--output", "-o", help="PNG file to write.")] = Path("board.png"),
    dpi: Annotated[int, typer.Option(help="Printer resolution, dots per inch (72-2400).")] = 300,
    preset: PresetOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
):
    """Write the configured ChArUco board as a PNG to print at 100 % scale, and its dimensions."""
    from rig.charuco import Target

    if not 72 <= dpi <= 2400:
        fail([("--dpi", f"{dpi} is outside 72-2400")])
    check_output_path("--output", output)
    camera = camera_section(preset, config, set_)
    spec = camera.board
    px_per_square = round(spec.square_length / 0.0254 * dpi)
    image = Target(spec).image(px_per_square)[0]
    atomic_write_bytes(output, cv2.imencode(".png", image)[1].tobytes())
    width, height = spec.size
    table = Table(title=f"ChArUco board {escape(str(output))}")
    table.add_column("")
    table.add_column("value", justify="right")
    for name, value in [
        ("squares (x, y)", f"{spec.squares[0]} x {spec.squares[1]}"),
        ("square edge", f"{spec.square_length * 1e3:.2f} mm"),
        ("marker edge", f"{spec.marker_length * 1e3:.2f} mm"),
        ("chessboard", f"{width * 1e3:.1f} x {height * 1e3:.1f} mm"),
        ("with white margin", f"{image.shape[1] / dpi * 25.4:.1f} x {image.shape[0] / dpi * 25.4:.1f} mm"),
        ("dictionary", spec.dictionary + (" (legacy pattern)" if spec.legacy_pattern else "")),
        ("image", f"{image.shape[1]} x {image.shape[0]} px at {dpi} dpi ({px_per_square} px per square)"),
    ]:
        table.add_row(name, value)
    out.print(table)
    out.print("Print at 100 % (no 'fit to page'), measure a square: it must be "
              f"{spec.square_length * 1e3:.2f} mm, else set rig.camera.board.square_length and marker_length to what you measure.")


def calibrate_camera(
    images: Annotated[list[Path], typer.Argument(help="Images of the board in many orientations, covering the image.")],
    model: Annotated[str, typer.Option(help="Distortion model: none, radial2, standard (k1 k2 p1 p2), full (+k3), rational.")] = "standard",
    output: OutputOpt = None,
    preset: PresetOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
):
    """Intrinsics and lens distortion from ChArUco views (cv2.calibrateCamera), with the reprojection error."""
    from rig.calibration import DISTORTION_MODELS, calibrate_intrinsics

    if model not in DISTORTION_MODELS:
        fail([("--model", f"{model!r} is not one of {', '.join(DISTORTION_MODELS)}")])
    check_output_path("--output", output)
    camera = camera_section(preset, config, set_)
    try:
        result = calibrate_intrinsics(read_images(images, "IMAGES"), camera, model)
    except ValueError as e:
        fail([("IMAGES", str(e))])
    k = result.camera_matrix
    table = Table(title=f"camera intrinsics from {len(result.used)} of {len(images)} images")
    table.add_column("")
    table.add_column("value", justify="right")
    table.add_row("focal length fx, fy", f"{k[0, 0]:.2f}, {k[1, 1]:.2f} px")
    table.add_row("principal point cx, cy", f"{k[0, 2]:.2f}, {k[1, 2]:.2f} px")
    table.add_row("distortion", ", ".join(f"{v:.5f}" for v in result.distortion) or "none")
    table.add_row("RMS reprojection error", f"{result.rms:.3f} px")
    worst = np.argsort(result.per_view_rms)[::-1][:3]
    table.add_row("worst views", ", ".join(f"{images[result.used[i]].name} {result.per_view_rms[i]:.3f} px" for i in worst))
    out.print(table)
    if result.rms > camera.max_reprojection_error:
        out.print(f"[yellow]the RMS error exceeds rig.camera.max_reprojection_error = {camera.max_reprojection_error} px: "
                  "frames would be rejected; retake blurred views or choose another --model[/]")
    if output is not None:
        write_fragment(output, result.config_update())


def locate_camera(
    views: Annotated[Path, typer.Argument(help="CSV with columns image,x,y,z,alpha,beta,gamma: an image of the board "
                                               "and the platform pose it was taken at (m, rad; image paths relative to the CSV).")],
    output: OutputOpt = None,
    preset: PresetOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
):
    """The camera's place on the frame (camera-to-frame transform) from the board at known platform poses."""
    from rig.calibration import locate_camera as locate

    check_output_path("--output", output)
    camera = camera_section(preset, config, set_)
    if not views.is_file():
        fail([("VIEWS", f"{views}: no such file")])
    with views.open(newline="") as f:
        rows = list(csv.DictReader(f))
    missing = [c for c in ("image", *POSE_COLUMNS) if not rows or c not in rows[0]]
    if missing:
        fail([("VIEWS", f"{views}: needs a header row and the columns {', '.join(missing)}")])
    try:
        poses = np.array([[float(row[c]) for c in POSE_COLUMNS] for row in rows])
    except (TypeError, ValueError) as e:
        fail([("VIEWS", f"{views}: a pose value is not a number ({e})")])
    paths = [views.parent / row["image"] for row in rows]
    try:
        placement = locate(read_images(paths, "VIEWS"), poses, camera)
    except ValueError as e:
        fail([("VIEWS", str(e))])
    fields = placement.config_update()
    table = Table(title=f"camera on the frame from {len(placement.used)} of {len(rows)} views ({placement.corners} corners)")
    table.add_column("")
    table.add_column("value", justify="right")
    table.add_row("position", ", ".join(f"{v:.4f}" for v in fields["position"]) + " m")
    table.add_row("orientation (Z-Y-X)", ", ".join(f"{v:.4f}" for v in fields["orientation"]) + " rad  ("
                  + ", ".join(f"{np.degrees(v):.2f}" for v in fields["orientation"]) + " deg)")
    table.add_row("RMS reprojection error", f"{placement.rms:.3f} px")
    out.print(table)
    if output is not None:
        write_fragment(output, fields)


def camera_twin(
    write_config: Annotated[Path | None, typer.Option(help="Write the driver's configuration (pose_source camera, "
                                                            "camera.source this stream) here, TOML.")] = None,
    preset: PresetOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
):
    """The twin's camera in a process of its own: frames rendered from the twin's pose server (rig.pose_url, as
    written by `rig twin --write-config`) at rig.camera.synthetic.fps, served as MJPEG over HTTP on 127.0.0.1."""
    import signal
    import threading

    from cdpr_ti.config import make_config, to_toml
    from rig.errors import DeviceError
    from rig.synthetic_camera import SyntheticCamera
    from rig.twin_pose import TwinPoseSource

    check_output_path("--write-config", write_config)
    cfg = resolve(preset, config, set_)
    poses = TwinPoseSource(cfg.rig.pose_url)
    try:
        poses.open()
    except DeviceError as e:
        fail([("rig.pose_url", str(e))])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    camera = SyntheticCamera(cfg.rig.camera, reference_pose=cfg.mechanism.initial_pose, follow=poses)
    url = camera.start()
    try:
        if write_config is not None:
            driver = make_config(cfg, overrides={"rig.pose_source": "camera", "rig.camera.source": url})
            atomic_write_text(write_config, to_toml(driver))
            out.print(f"driver configuration: {escape(str(write_config))}")
        synth = cfg.rig.camera.synthetic
        out.print(f"camera stream {url} ({synth.fps:g} fps, latency {synth.latency:g} s, blur {synth.blur_sigma:g} px, "
                  f"noise {synth.noise_sigma:g}) following {cfg.rig.pose_url}; Ctrl-C stops it")
        stop.wait()
    finally:
        camera.stop()
        poses.close()
    out.print(f"camera stopped after {camera.frames_rendered} frames")


def register(rig_app: typer.Typer) -> None:
    """Add the camera commands to the ``rig`` command group."""
    rig_app.command("board")(board)
    rig_app.command("calibrate-camera")(calibrate_camera)
    rig_app.command("locate-camera")(locate_camera)
    rig_app.command("camera-twin")(camera_twin)
