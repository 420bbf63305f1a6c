"""Where the platform pose comes from on a rig: the pose-source interface and its sample type.

A pose source runs on its own (a thread, a process, a device) and is polled by the control loop without
blocking. Sources: the digital twin's direct pose (``rig.twin``) and the camera (``rig.camera``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class PoseSample:
    """One measured platform pose.

    pose: (6,) x, y, z in m and alpha, beta, gamma in rad (Z-Y-X Euler angles, R = Rz(gamma) Ry(beta) Rx(alpha)),
    the platform frame in the mechanism (world) frame; t_capture: ``time.monotonic()`` when it was measured
    (the camera's capture time, not the time it was read), s.
    """

    pose: np.ndarray
    t_capture: float


class PoseSource(Protocol):
    """What the control loop needs from a pose measurement."""

    def open(self) -> None:
        """Start measuring (connect, start threads); raises :class:`rig.errors.DeviceError` if it cannot."""

    def latest(self) -> PoseSample | None:
        """The newest pose measured so far, without blocking; None before the first one."""

    def close(self) -> None:
        """Stop measuring and release the device; safe to call twice."""
