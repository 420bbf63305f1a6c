"""Write an :class:`~cdpr_ti.apps.evaluate.Evaluation` as a Rerun recording (``.rrd``), opened with ``rerun FILE``.

Entity tree (``<group>`` and ``<member>`` are slugs of the driver's group and label):

- ``/frame``: the frame outline, ``/frame/nominal_anchors`` and ``/frame/anchor_cubes`` (the d_rnd cubes), static.
- ``/targets``: one point per target, static.
- ``/trajectories/<group>/<member>``: the valid part of every drive of one driver, one strip per robot, static
  (Figure 7a: one 3D view per group shows them all).
- ``/drives/<group>/<member>/robot_NNN``: one subtree per robot and driver: ``anchors`` (static), ``ropes``
  (line strips coloured slack / in range / over the limit), ``platform`` (pose as a transform; ``plate`` and
  ``rod`` under it), ``trajectory`` (static), ``tension`` (one series per rope; ``tension/limits``: F_min, F_max),
  ``position`` (x, y, z) and ``orientation`` (alpha, beta, gamma), for the first ``evaluation.recorded_robots``
  robots of each driver (the trajectories of all robots are under ``/trajectories``).

Timelines: ``step`` (control step) and ``time`` (simulated time). Whole episodes are sent as columns.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cdpr_ti.apps.evaluate import DriveSet, Evaluation
from cdpr_ti.atomic import atomic_path
from cdpr_ti.sim.geometry import euler_to_matrix

SLACK, IN_RANGE, OVER = (66, 133, 244, 255), (52, 168, 83, 255), (234, 67, 53, 255)
PALETTE = [(230, 159, 0), (86, 180, 233), (0, 158, 115), (204, 121, 167), (213, 94, 0), (0, 114, 178), (240, 228, 66), (120, 120, 120)]
LIMIT_COLOR = (150, 150, 150)
APPLICATION_ID = "cdpr_ti"


def slug(text: str) -> str:
    """An entity-path-safe name: '+' -> 'p', '-' -> 'm', other non-alphanumerics -> '_'."""
    text = text.replace("+", "p").replace("-", "m")
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_") or "x"


def set_path(s: DriveSet) -> str:
    return f"{slug(s.group)}/{slug(s.label)}"


def robot_path(s: DriveSet, robot: int) -> str:
    return f"/drives/{set_path(s)}/robot_{robot:03d}"


def rope_colors(tensions: np.ndarray, low: float, high: float) -> np.ndarray:
    """(..., n) N -> (..., n, 4) uint8 RGBA: slack (below F_min) blue, in range green, over F_max red."""
    out = np.empty(tensions.shape + (4,), dtype=np.uint8)
    out[...] = IN_RANGE
    out[tensions < low] = SLACK
    out[tensions > high] = OVER
    return out


def blueprint(evaluation: Evaluation) -> rrb.Blueprint:
    """3D views of all trajectories (one tab per group) beside one robot's ropes, tensions and pose."""
    groups = list(evaluation.groups)
    first = evaluation.sets[0]
    focus = robot_path(first, 0)
    pose0 = np.asarray(evaluation.config.mechanism.initial_pose[:3], dtype=float)
    eye = rrb.EyeControls3D(position=pose0 + [2.4, -3.0, 2.0], look_target=pose0, eye_up=[0.0, 0.0, 1.0])
    overview = rrb.Tabs(*[
        rrb.Spatial3DView(name=f"All drives: {g}", origin="/", eye_controls=eye,
                          contents=["+ /frame/**", "+ /targets/**", f"+ /trajectories/{slug(g)}/**"])
        for g in groups
    ])
    plots = [rrb.TimeSeriesView(name=f"Tensions, {first.group} (robot 0)", origin=f"{focus}/tension")]
    partner = next((s for s in evaluation.sets if s.label == first.label and s.kind == first.kind
                    and s.compensator != first.compensator and s.frame_yaw_deg == first.frame_yaw_deg), None)
    if partner is not None:
        plots.append(rrb.TimeSeriesView(name=f"Tensions, {partner.group} (robot 0)", origin=f"{robot_path(partner, 0)}/tension"))
    detail = rrb.Vertical(
        rrb.Spatial3DView(name=f"Robot 0, {first.group}: {first.label}", origin="/", eye_controls=eye,
                          contents=["+ /frame/**", f"+ {focus}/**"]),
        rrb.Horizontal(*plots),
        rrb.Horizontal(
            rrb.TimeSeriesView(name="Position (m)", origin=f"{focus}/position"),
            rrb.TimeSeriesView(name="Orientation (rad)", origin=f"{focus}/orientation"),
        ),
        row_shares=[2, 2, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(overview, detail, column_shares=[1, 1]), rrb.TimePanel(timeline="step", state="collapsed"),
                         collapse_panels=True)


def _log_static_scene(rec: rr.RecordingStream, evaluation: Evaluation) -> None:
    cfg = evaluation.config
    nominal = np.asarray(cfg.mechanism.anchors, dtype=float)
    lo = np.minimum(nominal.min(axis=0), 0.0)
    hi = nominal.max(axis=0)
    lo[2] = 0.0
    wire = rr.components.FillMode.MajorWireframe
    rec.log("/frame", rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[(150, 150, 150)], radii=0.004, fill_mode=wire), static=True)
    rec.log("/frame/nominal_anchors", rr.Points3D(nominal, radii=0.02, colors=[(60, 60, 60)],
                                                  labels=[f"A{i + 1}" for i in range(len(nominal))]), static=True)
    edge = cfg.randomization.cube_edge
    rec.log("/frame/anchor_cubes", rr.Boxes3D(centers=nominal, sizes=np.full_like(nominal, edge),
                                              colors=[(120, 170, 230)], radii=0.002, fill_mode=wire), static=True)
    targets = {tuple(np.round(s.target, 6)): s.label for s in evaluation.sets}
    rec.log("/targets", rr.Points3D(np.array(list(targets)), radii=0.03, colors=[(220, 40, 40)],
                                    labels=[f"({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f})" for t in targets]), static=True)


def _log_set(rec: rr.RecordingStream, evaluation: Evaluation, s: DriveSet, color, detailed: int) -> None:
    cfg = evaluation.config
    mech = cfg.mechanism
    d = s.drives
    R, T1 = d.poses.shape[:2]
    n = mech.num_cables
    steps = np.arange(T1)
    index = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("time", duration=steps * cfg.environment.control_period)]
    valid_steps = d.valid_steps
    strips = [d.positions[r, : valid_steps[r] + 1].astype(np.float32) for r in range(R)]
    rec.log(f"/trajectories/{set_path(s)}", rr.LineStrips3D(strips, colors=[color], radii=0.003), static=True)
    attach = np.asarray(mech.attachments, dtype=float)
    rot = euler_to_matrix(d.poses[..., 3:])  # (R, T+1, 3, 3)
    points = d.positions[:, :, None, :] + np.einsum("rtij,cj->rtci", rot, attach)  # (R, T+1, n, 3)
    colors = rope_colors(d.tensions, mech.tension_min, mech.tension_max)
    ends = [rr.TimeColumn("step", sequence=[0, T1 - 1]), rr.TimeColumn("time", duration=[0.0, (T1 - 1) * cfg.environment.control_period])]
    limits = np.array([[mech.tension_min, mech.tension_max]] * 2)  # a constant line: its two end points suffice
    rope_names = [f"rope {i + 1}" for i in range(n)]
    plate = np.maximum(np.abs(attach[:, :2]).max(axis=0), 0.02)  # half sizes of the plate, m
    rod_top = attach[:, 2].max()
    for r in range(min(R, detailed)):
        base = robot_path(s, r)
        rec.log(f"{base}/anchors", rr.Points3D(d.anchors[r], radii=0.015, colors=[color]), static=True)
        rec.log(f"{base}/trajectory", rr.LineStrips3D([strips[r]], colors=[color], radii=0.004), static=True)
        rec.log(f"{base}/tension", rr.SeriesLines(names=rope_names), static=True)
        rec.send_columns(f"{base}/tension", indexes=index, columns=rr.Scalars.columns(scalars=d.tensions[r]))
        rec.log(f"{base}/tension/limits", rr.SeriesLines(names=["F_min", "F_max"], colors=[LIMIT_COLOR, LIMIT_COLOR]), static=True)
        rec.send_columns(f"{base}/tension/limits", indexes=ends, columns=rr.Scalars.columns(scalars=limits))
        rec.log(f"{base}/position", rr.SeriesLines(names=["x", "y", "z"]), static=True)
        rec.send_columns(f"{base}/position", indexes=index, columns=rr.Scalars.columns(scalars=d.poses[r, :, :3]))
        rec.log(f"{base}/orientation", rr.SeriesLines(names=["alpha", "beta", "gamma"]), static=True)
        rec.send_columns(f"{base}/orientation", indexes=index, columns=rr.Scalars.columns(scalars=d.poses[r, :, 3:]))
        segs = np.stack([np.broadcast_to(d.anchors[r], (T1, n, 3)), points[r]], axis=2).reshape(T1 * n, 2, 3)
        rec.send_columns(f"{base}/ropes", indexes=index, columns=rr.LineStrips3D.columns(
            strips=segs.astype(np.float32), colors=colors[r].reshape(T1 * n, 4)).partition([n] * T1))
        rec.send_columns(f"{base}/platform", indexes=index, columns=rr.Transform3D.columns(
            translation=d.positions[r], mat3x3=rot[r].reshape(T1, 9)))
        rec.log(f"{base}/platform/plate", rr.Boxes3D(half_sizes=[[plate[0], plate[1], 0.005]], colors=[color]), static=True)
        rec.log(f"{base}/platform/rod", rr.LineStrips3D([[[0, 0, 0], [0, 0, rod_top]]], colors=[color], radii=0.006), static=True)


def write_recording(evaluation: Evaluation, path: str | Path) -> Path:
    """Write the recording atomically (a temporary file renamed into place once complete) and return its path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"evaluate-{path.stem}")
        rec.set_log_time_enabled(False)  # only the step and time timelines
        rec.set_log_tick_enabled(False)
        rec.save(tmp, default_blueprint=blueprint(evaluation))
        _log_static_scene(rec, evaluation)
        members: dict[str, int] = {}
        detailed = evaluation.config.evaluation.recorded_robots
        for s in evaluation.sets:
            k = members.setdefault(s.label, len(members))
            _log_set(rec, evaluation, s, PALETTE[k % len(PALETTE)], detailed)
        rec.flush()
        rec.disconnect()
    return path
