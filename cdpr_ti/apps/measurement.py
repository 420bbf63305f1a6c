"""Sensor noise on drive data: what a rig's pose tracker, load cells and winch encoders add to the truth."""

from __future__ import annotations

import numpy as np

from cdpr_ti.apps.drive_quality import Drives
from cdpr_ti.config.identification import Noise


def add_noise(drives: Drives, noise: Noise, seed: int | None = None) -> Drives:
    """The drives as the sensors of ``noise`` would report them (seeded; ``seed`` overrides ``noise.seed``).

    Poses get Gaussian noise (noise.pose_mm per axis, noise.angle_deg per Euler angle), tensions Gaussian noise
    (noise.tension N per sample) plus one constant offset per robot and rope (std noise.tension_offset N); rope
    commands are rounded to multiples of noise.rope_quantum m. Validity and anchors are kept (the rig's own
    limits decide validity from its raw signals). Arrays keep their shapes: poses (R, T+1, 6), tensions (R, T+1, n).
    """
    rng = np.random.default_rng(noise.seed if seed is None else seed)
    poses = np.array(drives.poses, dtype=float)
    poses[..., :3] += rng.normal(0.0, noise.pose_mm * 1e-3, poses[..., :3].shape)
    poses[..., 3:] += rng.normal(0.0, np.radians(noise.angle_deg), poses[..., 3:].shape)
    tensions = np.array(drives.tensions, dtype=float)
    offset = rng.normal(0.0, noise.tension_offset, (tensions.shape[0], 1, tensions.shape[2]))
    tensions += rng.normal(0.0, noise.tension, tensions.shape) + offset
    ropes = np.array(drives.rope_commands, dtype=float)
    if noise.rope_quantum > 0:
        ropes = np.round(ropes / noise.rope_quantum) * noise.rope_quantum
    return Drives(poses, tensions, ropes, np.array(drives.valid), np.array(drives.anchors))


def rope_length_sigma(noise: Noise, floor: float) -> float:
    """Std of one rope-length sample from the rope command alone (quantization) plus the model ``floor``, m."""
    return float(np.sqrt(noise.rope_quantum**2 / 12.0 + floor**2))
