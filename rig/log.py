"""What a rig drive writes into its run folder, incrementally (a crash keeps everything up to the last period).

| file | content |
| --- | --- |
| ``config.toml`` | the resolved configuration of the drive (agent's environment, the rig's mechanism and rig section) |
| ``periods.jsonl`` | one JSON line per period, appended and flushed as it ends: k, t (s since deadline 0), late (s after its deadline), tension (N), tension_age, pose (m, rad), pose_age (s), feedback (winch encoders, m), rope_command (d_k, m), valid, then action, command (d_{k+1}) and timing (s per stage) |
| ``devices.jsonl`` | the raw device log, ``t`` (monotonic s) and ``wall`` (Unix time) on every line: device events (open, tare offsets, enable, home, hold, errors), per period a ``read`` (DAQ values before tare, N; encoders, m; the pose's capture time) and the ``setpoints`` sent (m) |
| ``events.jsonl`` | state changes and the stop: kind, reason, period |
| ``trajectory.npz`` | written on any stop: the trajectory file of ``cdpr-ti evaluate`` (one driver of kind ``rig``, anchors NaN) |
| ``summary.json`` | stop reason, drive quality, loop timing |
| ``drive.rrd`` | Rerun recording, the layout of ``cdpr-ti evaluate`` |
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from cdpr_ti.apps.drive_quality import Drives, quality
from cdpr_ti.apps.evaluate import DriveSet, Evaluation, save_trajectories
from cdpr_ti.atomic import atomic_write_text
from cdpr_ti.config import Config, to_toml

PERIODS, DEVICES, EVENTS = "periods.jsonl", "devices.jsonl", "events.jsonl"
TRAJECTORY, SUMMARY, RECORDING, CONFIG = "trajectory.npz", "summary.json", "drive.rrd", "config.toml"


def _json_line(record: dict) -> str:
    return json.dumps(record, allow_nan=True, separators=(",", ":")) + "\n"


class RunLog:
    """The logs of one drive in ``folder`` (created). Each line is flushed to the OS when written."""

    def __init__(self, folder: str | Path, cfg: Config):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.folder / CONFIG, to_toml(cfg))
        # kept open for the whole drive (closed by close()): one flushed line per period
        self._files = {name: open(self.folder / name, "a", encoding="utf-8")  # noqa: SIM115
                       for name in (PERIODS, DEVICES, EVENTS)}

    def _write(self, name: str, record: dict) -> None:
        f = self._files[name]
        f.write(_json_line(record))
        f.flush()

    def period(self, record: dict) -> None:
        self._write(PERIODS, record)

    def device(self, what: str, **data) -> None:
        self._write(DEVICES, {"t": time.monotonic(), "wall": time.time(), "what": what, **data})

    def event(self, what: str, **data) -> None:
        self._write(EVENTS, {"t": time.monotonic(), "wall": time.time(), "what": what, **data})

    def close(self) -> None:
        for f in self._files.values():
            f.close()


def drives_from_log(folder: str | Path, steps: int, n: int) -> Drives:
    """The points of ``periods.jsonl`` as a one-robot :class:`Drives` of ``steps`` commands (what a crashed drive
    leaves; points never reached are NaN and invalid)."""
    poses, tensions = np.full((1, steps + 1, 6), np.nan), np.full((1, steps + 1, n), np.nan)
    ropes, valid = np.full((1, steps + 1, n), np.nan), np.zeros((1, steps + 1), dtype=bool)
    with open(Path(folder) / PERIODS, encoding="utf-8") as f:
        for line in f:
            try:
                r = json.loads(line)
            except ValueError:  # a line cut short by a crash
                continue
            k = r["k"]
            tensions[0, k], ropes[0, k], valid[0, k] = r["tension"], r["rope_command"], r["valid"]
            if r["pose"] is not None:
                poses[0, k] = r["pose"]
    return Drives(poses, tensions, ropes, valid, np.full((1, n, 3), np.nan))


def rig_evaluation(cfg: Config, drives: Drives, label: str, seconds: float) -> Evaluation:
    """One rig drive as an :class:`Evaluation` with one driver of kind ``rig`` (group ``rig``), for the evaluation
    file writers (trajectory .npz, Rerun recording)."""
    target = np.asarray(cfg.environment.target, dtype=float)
    s = DriveSet(group="rig", label=label, kind="rig", target=target, compensator=cfg.compensator.mode != "off",
                 frame_yaw_deg=0.0, speed=None, drives=drives, metrics=quality(drives, target))
    return Evaluation(cfg, [s], {"rig": s.metrics}, seconds)


def timing_summary(timings: np.ndarray, lateness: np.ndarray, period: float, stages: tuple[str, ...]) -> dict:
    """Loop timing: per stage mean / p99 / max in ms and share of the period; wake-up lateness (jitter) in ms."""
    out: dict = {"period_ms": period * 1e3, "periods": len(lateness)}
    if len(lateness):
        late = np.asarray(lateness) * 1e3
        out["jitter_ms"] = {"mean": float(late.mean()), "p99": float(np.percentile(late, 99)), "max": float(late.max())}
    if len(timings):
        ms = np.asarray(timings) * 1e3
        for j, name in enumerate(stages):
            out[name] = {"mean_ms": float(ms[:, j].mean()), "p99_ms": float(np.percentile(ms[:, j], 99)),
                         "max_ms": float(ms[:, j].max()), "share": float(ms[:, j].mean() / (period * 1e3))}
        total = ms.sum(axis=1)
        out["total"] = {"mean_ms": float(total.mean()), "p99_ms": float(np.percentile(total, 99)),
                        "max_ms": float(total.max()), "share": float(total.mean() / (period * 1e3))}
    return out


def write_results(folder: str | Path, cfg: Config, evaluation: Evaluation, summary: dict, rerun: bool) -> list[Path]:
    """trajectory.npz, summary.json and (``rerun``) drive.rrd, each written atomically."""
    folder = Path(folder)
    written = [save_trajectories(evaluation, folder / TRAJECTORY),
               atomic_write_text(folder / SUMMARY, json.dumps(summary, indent=2, default=float))]
    if rerun:
        from cdpr_ti.adapters.rerun_recording import write_recording

        written.append(write_recording(evaluation, folder / RECORDING))
    return written
