"""Camera pose accuracy and detector speed on synthetic frames at the paper's geometry (issue 14).

Renders the board for random platform poses over the agents' workspace (x-y within --radius of Pos0, z within
+-0.05 m, tilts and yaw up to --tilt rad), detects it (ChArUco + IPPE + LM) and compares the platform pose with the
truth: position error mm and rotation error deg (geodesic angle), median and 95th percentile, per image condition.
Detection runs single-threaded (cv2.setNumThreads(1)), on the whole frame and, as the pose source does from the second
frame on, in the window around where the board was last seen; the tracked rate is printed as a ratio to the paper's
30 fps camera (the baseline).

Then (--served) the twin's camera served over HTTP and read by the pose source while the platform moves: the latency
from the frame being rendered to its pose in latest(), and how far t_capture is from the render time.

    .venv/bin/python benchmarks/camera_pose.py [--poses 200] [--mount below|corner] [--served 10]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cdpr_ti.config.camera import Camera
from cdpr_ti.sim.geometry import euler_to_matrix, matrix_to_euler
from rig.charuco import CameraModel, Target
from rig.synthetic_camera import FrameRenderer

POS0 = np.array([0.0, 0.0, 0.75, 0.0, 0.0, 0.0])
CONDITIONS = {
    "clean": {},
    "noisy (blur 1 px, noise 5/255)": {"blur_sigma": 1.0, "noise_sigma": 5.0},
    "noisy + lens distortion": {"blur_sigma": 1.0, "noise_sigma": 5.0, "distortion": [-0.25, 0.08, 0.0, 0.0, 0.0]},
}


def look_at(position: np.ndarray, target: np.ndarray) -> list[float]:
    """Z-Y-X Euler angles of an OpenCV camera at ``position`` whose optical axis points at ``target``."""
    z = (target - position) / np.linalg.norm(target - position)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return matrix_to_euler(np.stack([x, np.cross(z, x), z], axis=1)).tolist()


MOUNTS = {
    "below": {},  # the default: camera on the frame's base under Pos0, looking up at the plate's underside (0.75 m)
    "corner": {  # camera on a bottom corner of the frame, 1.6 m from Pos0, looking at it obliquely
        "position": [-1.0, -1.0, 0.0],
        "orientation": look_at(np.array([-1.0, -1.0, 0.0]), POS0[:3]),
        "focal_length": [1100.0, 1100.0],
    },
}


def workspace_poses(count: int, radius: float, tilt: float, rng: np.random.Generator) -> np.ndarray:
    """(count, 6) platform poses: x-y uniform in a disc of ``radius`` around Pos0, z +-0.05 m, angles +-tilt rad."""
    r, phi = radius * np.sqrt(rng.uniform(size=count)), rng.uniform(0, 2 * np.pi, count)
    poses = np.tile(POS0, (count, 1))
    poses[:, 0] += r * np.cos(phi)
    poses[:, 1] += r * np.sin(phi)
    poses[:, 2] += rng.uniform(-0.05, 0.05, count)
    poses[:, 3:] = rng.uniform(-tilt, tilt, (count, 3))
    return poses


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Position error mm and rotation error deg (angle of R_true^T R_estimate) of two (6,) poses."""
    relative = euler_to_matrix(truth[3:]).T @ euler_to_matrix(estimate[3:])
    angle = np.arccos(np.clip((np.trace(relative) - 1) / 2, -1.0, 1.0))
    return 1e3 * float(np.linalg.norm(estimate[:3] - truth[:3])), float(np.degrees(angle))


def run_condition(camera: Camera, poses: np.ndarray, seed: int) -> dict:
    renderer, target, model = FrameRenderer(camera), Target(camera.board), CameraModel(camera)
    rng = np.random.default_rng(seed)
    position, rotation, seconds, tracked, corners, measured, rejected = [], [], [], [], [], [], 0
    for truth in poses:
        frame = renderer.render(truth, rng)
        start = time.perf_counter()
        detection = target.detect(frame)
        board = model.board_pose(detection) if detection.count >= camera.min_corners else None
        seconds.append(time.perf_counter() - start)
        window = target.search_window(detection, model.image_size)
        if window is not None:  # as the pose source does next frame: search near where the board was seen
            start = time.perf_counter()
            again = target.detect(frame, window)
            if again.count >= camera.min_corners:
                model.board_pose(again)
            tracked.append(time.perf_counter() - start)
        if board is None or board.rms > camera.max_reprojection_error:
            rejected += 1
            continue
        p, r = pose_errors(model.platform_pose(board.camera_from_board), truth)
        position.append(p)
        rotation.append(r)
        corners.append(detection.count)
        measured.append(truth)
    return {"position": np.array(position), "rotation": np.array(rotation), "seconds": np.array(seconds), "tracked": np.array(tracked),
            "poses": np.array(measured), "last_frame": frame,
            "corners": np.array(corners), "rejected": rejected}


def served_latency(camera: Camera, seconds: float, speed: float = 0.1) -> dict:
    """The twin's camera served over HTTP at camera.synthetic.fps and read by the pose source, polled every 25 ms
    like the control loop, while the platform moves along x at ``speed`` m/s from x0 = -speed * seconds / 2: the
    measured x dates the frame it came from (t_shown = x / speed), so latency = poll time - t_shown and the timestamp
    error = t_capture - t_shown."""
    from rig.camera import CameraPoseSource
    from rig.synthetic_camera import SyntheticCamera

    twin = SyntheticCamera(camera, POS0)
    url = twin.start()
    source = CameraPoseSource(camera.model_copy(update={"source": url}))
    start = time.monotonic() + 1.0  # motion (and the clock of x) starts after a second of warm-up

    def x_at(t: float) -> float:
        return speed * (t - start) - speed * seconds / 2

    latency, stamp_error, lost, polls = [], [], 0, 0
    source.open()
    try:
        end = start + seconds
        while (now := time.monotonic()) < end:
            twin.set_pose(POS0 + [x_at(now), 0, 0, 0, 0, 0])
            if now > start + 0.3:
                sample = source.latest()
                polls += 1
                if sample is None or now - sample.t_capture > camera.max_pose_age:
                    lost += 1
                else:
                    shown = start + (sample.pose[0] + speed * seconds / 2) / speed
                    latency.append(now - shown)
                    stamp_error.append(sample.t_capture - shown)
            time.sleep(0.025 - (time.monotonic() - now) % 0.025)
    finally:
        source.close()
        twin.stop()
    return {"latency": np.array(latency), "stamp_error": np.array(stamp_error), "lost": lost, "polls": polls,
            "accepted": source.accepted, "frames": source.frames, "rendered": twin.frames_rendered}


def plot(results: dict, camera: Camera, path: Path) -> None:
    """A noisy frame as the camera sees it (last pose of the run), and each condition's position error over x-y."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 1 + len(results), figsize=(5 * (1 + len(results)), 4.2))
    frame = results[list(results)[1]]["last_frame"]
    axes[0].imshow(frame, cmap="gray", vmin=0, vmax=255)
    axes[0].set_title(f"camera view ({frame.shape[1]}x{frame.shape[0]}, noisy)")
    axes[0].axis("off")
    for ax, (name, result) in zip(axes[1:], results.items()):
        points = ax.scatter(result["poses"][:, 0], result["poses"][:, 1], c=result["position"], s=14, cmap="viridis",
                            vmin=0, vmax=max(1.0, np.percentile(result["position"], 95)))
        ax.set_aspect("equal")
        ax.set_xlabel("x, m")
        ax.set_ylabel("y, m")
        ax.set_title(f"{name}\nposition error, mm ({len(result['position'])} valid)", fontsize=9)
        fig.colorbar(points, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", type=int, default=200, help="random workspace poses per condition")
    parser.add_argument("--radius", type=float, default=0.6, help="x-y distance from Pos0, m")
    parser.add_argument("--tilt", type=float, default=0.3, help="largest |alpha|, |beta|, |gamma|, rad")
    parser.add_argument("--mount", choices=sorted(MOUNTS), default="below")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--png", type=Path, default=None, help="write a figure: a noisy frame, and the position error over x-y")
    parser.add_argument("--served", type=float, default=10.0, help="seconds of the served camera (MJPEG over HTTP) read by "
                        "the pose source at 30 fps, noisy frames (0: skip)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    poses = workspace_poses(args.poses, args.radius, args.tilt, np.random.default_rng(args.seed))
    base = Camera(**MOUNTS[args.mount])
    console = Console(width=180)
    console.print(f"mount {args.mount}: camera at {base.position} m, f = {base.focal_length[0]:.0f} px, "
                  f"{base.image_size[0]}x{base.image_size[1]}; board {base.board.squares} x {base.board.square_length * 1e3:.0f} mm "
                  f"under the plate; {args.poses} poses, x-y within {args.radius} m of Pos0, angles within +-{args.tilt} rad")
    table = Table(title="platform pose from synthetic frames against ground truth")
    for column in ("condition", "valid", "corners", "pos median mm", "pos p95 mm", "rot median deg", "rot p95 deg",
                   "full frame ms", "tracked ms", "fps full", "fps tracked", "tracked x 30 fps"):
        table.add_column(column, justify="right")
    results = {}
    for name, changes in CONDITIONS.items():
        synthetic = base.synthetic.model_copy(update={k: v for k, v in changes.items() if k != "distortion"})
        camera = base.model_copy(update={"synthetic": synthetic, "distortion": changes.get("distortion", base.distortion)})
        result = results[name] = run_condition(camera, poses, args.seed)
        seconds, tracked = float(np.median(result["seconds"])), float(np.median(result["tracked"]))
        table.add_row(
            name, f"{len(result['position'])}/{args.poses}", f"{np.median(result['corners']):.0f}",
            f"{np.median(result['position']):.2f}", f"{np.percentile(result['position'], 95):.2f}",
            f"{np.median(result['rotation']):.3f}", f"{np.percentile(result['rotation'], 95):.3f}",
            f"{1e3 * seconds:.1f}", f"{1e3 * tracked:.1f}", f"{1 / seconds:.0f}", f"{1 / tracked:.0f}", f"{1 / tracked / 30:.2f}",
        )
    console.print(table)
    if args.png is not None:
        plot(results, base, args.png)
        console.print(f"wrote {args.png}")
    if args.served > 0:
        table = Table(title=f"served camera at {base.synthetic.fps:.0f} fps, platform moving 0.1 m/s, polled every 25 ms for {args.served:.0f} s")
        for column in ("condition", "frames rendered", "frames read", "poses accepted", "polls with pose lost",
                       "latency median ms", "latency p95 ms", "t_capture - t_shown median ms"):
            table.add_column(column, justify="right")
        for name in list(CONDITIONS)[:2]:
            camera = base.model_copy(update={"synthetic": base.synthetic.model_copy(update=CONDITIONS[name])})
            result = served_latency(camera, args.served)
            latency, stamp = 1e3 * result["latency"], 1e3 * result["stamp_error"]
            table.add_row(name, str(result["rendered"]), str(result["frames"]), str(result["accepted"]),
                          f"{result['lost']}/{result['polls']}", f"{np.median(latency):.1f}",
                          f"{np.percentile(latency, 95):.1f}", f"{np.median(stamp):.1f}")
        console.print(table)
    console.print(f"load average during the run: {', '.join(f'{v:.1f}' for v in os.getloadavg())} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
