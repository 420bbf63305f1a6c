"""The numbers a simulator step needs, derived once from a :class:`Config`, and the packed array layout.

State per robot, one row of ``state`` (N, state_width):
``[x (3) | q (4) | v (3) | omega (3) | d (n) | f (n) | status (1)]`` with x the centre-of-mass position
(m, world), q the orientation quaternion (w, x, y, z) of the platform frame, v the centre-of-mass
velocity (m/s, world), omega the angular velocity (rad/s, platform axes), d the cumulative rope
command (m reeled in since reset), f the rope tensions at the end of the last step (N) and status
(0 running, 1 frozen after a numerical blow-up, 2 frozen because no feasible pretension exists).

Parameters per robot, one row of ``params`` (N, 4 n): ``[anchors (3 n, row-major) | rest (n)]`` where
``rest_i = L0_i - f0_i / k`` is the unstretched length at d = 0, so that the elongation is
``e_i = L_i - rest_i + d_i`` (Eq. 3, with d reeled in counted positive).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_ti.sim.geometry import active_axes, euler_to_matrix, matrix_to_quat

RUNNING, UNSTABLE, INFEASIBLE = 0, 1, 2


@dataclass(frozen=True)
class Layout:
    """Column offsets into the packed ``state`` and ``params`` arrays for ``n`` ropes."""

    n: int

    X = slice(0, 3)
    Q = slice(3, 7)
    V = slice(7, 10)
    W = slice(10, 13)

    @property
    def D(self) -> slice:
        return slice(13, 13 + self.n)

    @property
    def F(self) -> slice:
        return slice(13 + self.n, 13 + 2 * self.n)

    @property
    def STATUS(self) -> int:
        return 13 + 2 * self.n

    @property
    def state_width(self) -> int:
        return 14 + 2 * self.n

    @property
    def ANCHORS(self) -> slice:
        return slice(0, 3 * self.n)

    @property
    def REST(self) -> slice:
        return slice(3 * self.n, 4 * self.n)

    @property
    def params_width(self) -> int:
        return 4 * self.n


@dataclass(frozen=True)
class RobotModel:
    """Everything shared by all robots of a batch (only the anchors and pretension differ per robot)."""

    num_cables: int
    axes: tuple[int, ...]  # active generalized coordinates among (x, y, z, rx, ry, rz)
    mass: float
    inertia: np.ndarray  # (3, 3) kg m^2 about the centre of mass, platform axes
    attachments_com: np.ndarray  # (n, 3) m, attachment points relative to the centre of mass, platform axes
    center_of_mass: np.ndarray  # (3,) m, platform frame
    gravity: np.ndarray  # (3,) m/s^2
    stiffness: float  # N/m
    damping: float  # N s/m
    linear_damping: float  # N s/m
    angular_damping: float  # N m s/rad
    control_period: float  # s
    substeps: int
    integrator: str
    length_profile: str
    damping_rate: str
    rope_law: str
    smooth_elongation: float  # m
    max_speed: float  # m/s and rad/s
    com0: np.ndarray  # (3,) centre of mass at Pos0, m
    quat0: np.ndarray  # (4,) orientation at Pos0

    @property
    def layout(self) -> Layout:
        return Layout(self.num_cables)

    @property
    def dt(self) -> float:
        return self.control_period / self.substeps

    @classmethod
    def from_config(cls, cfg) -> "RobotModel":
        mech, sim = cfg.mechanism, cfg.simulation
        pose0 = np.asarray(mech.initial_pose, dtype=float)
        rot0 = euler_to_matrix(pose0[3:])
        com = np.asarray(mech.center_of_mass, dtype=float)
        return cls(
            num_cables=mech.num_cables,
            axes=active_axes(mech.dof),
            mass=mech.mass,
            inertia=np.asarray(mech.inertia, dtype=float),
            attachments_com=np.asarray(mech.attachments, dtype=float) - com,
            center_of_mass=com,
            gravity=np.asarray(mech.gravity, dtype=float),
            stiffness=mech.rope_stiffness,
            damping=mech.rope_damping,
            linear_damping=mech.platform_linear_damping,
            angular_damping=mech.platform_angular_damping,
            control_period=cfg.environment.control_period,
            substeps=sim.substeps,
            integrator=sim.integrator,
            length_profile=sim.length_profile,
            damping_rate=sim.damping_rate,
            rope_law=sim.rope_law,
            smooth_elongation=sim.smooth_elongation,
            max_speed=sim.max_speed,
            com0=pose0[:3] + rot0 @ com,
            quat0=matrix_to_quat(rot0),
        )
