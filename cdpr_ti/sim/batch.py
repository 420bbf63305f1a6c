"""``BatchSim``: N randomized CDPRs integrated together by one Taichi kernel launch per control step.

State lives in one packed torch tensor (CPU or CUDA) that the kernel reads and writes in place, so
torch code can use :attr:`BatchSim.state` and the views in :meth:`BatchSim.tensors` without copies.
The array properties (``position``, ``tension``, ...) return numpy copies.
"""

from __future__ import annotations

import numpy as np
import taichi as ti
import torch

from cdpr_ti.config import Config
from cdpr_ti.sim.backend import init_taichi
from cdpr_ti.sim.geometry import matrix_to_euler, pretension_for, quat_to_matrix
from cdpr_ti.sim.kernels import step_kernel
from cdpr_ti.sim.model import INFEASIBLE, RUNNING, UNSTABLE, RobotModel


def draw_anchors(cfg: Config, rng: np.random.Generator, count: int) -> np.ndarray:
    """(count, n, 3) anchors drawn uniformly in a cube of edge ``randomization.cube_edge`` around nominal, m.

    Planar robots are perturbed in x and z only.
    """
    nominal = np.asarray(cfg.mechanism.anchors, dtype=float)
    half = 0.5 * cfg.randomization.cube_edge
    offset = rng.uniform(-half, half, size=(count,) + nominal.shape)
    if cfg.mechanism.dof == "planar":
        offset[..., 1] = 0.0
    return nominal + offset


class BatchSim:
    """A batch of ``num_envs`` robots sharing a configuration, each with its own anchors.

    anchors: (N, n, 3) m, or None to draw them per ``cfg.randomization`` (infeasible draws are
    redrawn or flagged per ``randomization.on_infeasible``; given anchors are only flagged).
    """

    def __init__(self, cfg: Config, num_envs: int, anchors: np.ndarray | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.cfg = cfg
        self.num_envs = num_envs
        self.model = RobotModel.from_config(cfg)
        self.layout = self.model.layout
        self.arch = init_taichi(cfg.simulation.arch, cfg.simulation.fast_math)
        self.device = torch.device("cuda" if self.arch == "cuda" else "cpu")
        f64 = cfg.simulation.precision == "f64"
        self.dtype = torch.float64 if f64 else torch.float32
        self._kernel = step_kernel(self.model, ti.f64 if f64 else ti.f32)
        self.rng = np.random.default_rng(cfg.randomization.seed)
        self.state = torch.zeros((num_envs, self.layout.state_width), dtype=self.dtype, device=self.device)
        self.params = torch.zeros((num_envs, self.layout.params_width), dtype=self.dtype, device=self.device)
        self._delta = torch.zeros((num_envs, self.model.num_cables), dtype=self.dtype, device=self.device)
        self.anchors = np.zeros((num_envs, self.model.num_cables, 3))
        self.pretension = np.zeros((num_envs, self.model.num_cables))
        self.feasible = np.zeros(num_envs, dtype=bool)
        self.redraws = 0
        if anchors is None:
            self.redraw_anchors()
        else:
            self.set_anchors(anchors)
        self.reset()

    # -- geometry ---------------------------------------------------------------------------------
    def redraw_anchors(self, mask: np.ndarray | None = None) -> None:
        """Draw new anchors for the robots in ``mask`` (all if None) with the seeded generator."""
        idx = np.arange(self.num_envs) if mask is None else np.flatnonzero(mask)
        anchors = draw_anchors(self.cfg, self.rng, len(idx))
        pre = pretension_for(self.cfg.mechanism, anchors)
        if self.cfg.randomization.on_infeasible == "redraw":
            for _ in range(self.cfg.randomization.max_redraws):
                bad = np.flatnonzero(~pre.feasible)
                if len(bad) == 0:
                    break
                self.redraws += len(bad)
                anchors[bad] = draw_anchors(self.cfg, self.rng, len(bad))
                sub = pretension_for(self.cfg.mechanism, anchors[bad])
                pre.tension[bad], pre.feasible[bad] = sub.tension, sub.feasible
        self._install(idx, anchors, pre.tension, pre.feasible)

    def set_anchors(self, anchors: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Install given anchors (M, n, 3) m for the robots in ``mask`` (all if None); infeasible ones are flagged."""
        idx = np.arange(self.num_envs) if mask is None else np.flatnonzero(mask)
        anchors = np.asarray(anchors, dtype=float)
        expected = (len(idx), self.model.num_cables, 3)
        if anchors.shape != expected:
            raise ValueError(f"anchors must have shape {expected} (robots, ropes, xyz), got {anchors.shape}")
        pre = pretension_for(self.cfg.mechanism, anchors)
        self._install(idx, anchors, pre.tension, pre.feasible)

    def _install(self, idx, anchors, tension, feasible) -> None:
        self.anchors[idx] = anchors
        self.pretension[idx] = np.where(feasible[:, None], tension, 0.0)
        self.feasible[idx] = feasible
        # Rope length at Pos0 and the unstretched length that gives the pretension there.
        rot0 = quat_to_matrix(self.model.quat0)
        points = self.model.com0 + self.model.attachments_com @ rot0.T  # (n, 3)
        length0 = np.linalg.norm(anchors - points, axis=-1)
        rest = length0 - self.pretension[idx] / self.model.stiffness
        params = np.concatenate([anchors.reshape(len(idx), -1), rest], axis=1)
        self.params[torch.as_tensor(idx, device=self.device)] = torch.as_tensor(params, dtype=self.dtype, device=self.device)

    # -- dynamics ---------------------------------------------------------------------------------
    def reset(self, mask: np.ndarray | None = None) -> None:
        """Robots in ``mask`` (all if None) back to Pos0, at rest, pretensioned, rope commands zeroed."""
        idx = np.arange(self.num_envs) if mask is None else np.flatnonzero(mask)
        lay = self.layout
        row = np.zeros(lay.state_width)
        row[lay.X], row[lay.Q] = self.model.com0, self.model.quat0
        rows = np.repeat(row[None], len(idx), axis=0)
        rows[:, lay.F] = self.pretension[idx]
        rows[:, lay.STATUS] = np.where(self.feasible[idx], RUNNING, INFEASIBLE)
        self.state[torch.as_tensor(idx, device=self.device)] = torch.as_tensor(rows, dtype=self.dtype, device=self.device)

    def step(self, delta) -> None:
        """Advance one control step. delta (N, n): m of rope reeled in (+) / paid out (-) during the step.

        A numpy array or a torch tensor (on the simulator's device for zero-copy) is accepted.
        """
        if isinstance(delta, torch.Tensor):
            delta = delta.to(device=self.device, dtype=self.dtype)
        else:
            delta = torch.as_tensor(np.asarray(delta), dtype=self.dtype, device=self.device)
        if delta.shape != self._delta.shape:
            raise ValueError(f"delta must have shape {tuple(self._delta.shape)} (robots, ropes), got {tuple(delta.shape)}")
        self._delta.copy_(delta)
        self._kernel(self.state, self.params, self._delta)

    # -- views ------------------------------------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        """Zero-copy torch views into the packed state: com, quat, velocity, omega, rope_command, tension, status."""
        lay = self.layout
        s = self.state
        return {
            "com": s[:, lay.X],
            "quat": s[:, lay.Q],
            "velocity": s[:, lay.V],
            "omega": s[:, lay.W],
            "rope_command": s[:, lay.D],
            "tension": s[:, lay.F],
            "status": s[:, lay.STATUS],
        }

    def _np(self, cols) -> np.ndarray:
        return self.state[:, cols].detach().cpu().numpy().astype(np.float64, copy=True)

    @property
    def rotation(self) -> np.ndarray:
        """(N, 3, 3) platform orientation."""
        return quat_to_matrix(self._np(self.layout.Q))

    @property
    def position(self) -> np.ndarray:
        """(N, 3) platform frame origin, m (world)."""
        return self._np(self.layout.X) - self.rotation @ self.model.center_of_mass

    @property
    def euler(self) -> np.ndarray:
        """(N, 3) Z-Y-X Euler angles (alpha, beta, gamma) of the platform, rad."""
        return matrix_to_euler(self.rotation)

    @property
    def pose(self) -> np.ndarray:
        """(N, 6) (x, y, z, alpha, beta, gamma), m and rad."""
        return np.concatenate([self.position, self.euler], axis=1)

    @property
    def velocity(self) -> np.ndarray:
        """(N, 3) centre-of-mass velocity, m/s (world)."""
        return self._np(self.layout.V)

    @property
    def angular_velocity(self) -> np.ndarray:
        """(N, 3) angular velocity in platform axes, rad/s."""
        return self._np(self.layout.W)

    @property
    def tension(self) -> np.ndarray:
        """(N, n) rope tensions at the end of the last step, N."""
        return self._np(self.layout.F)

    @property
    def rope_command(self) -> np.ndarray:
        """(N, n) cumulative rope reeled in since reset, m."""
        return self._np(self.layout.D)

    @property
    def status(self) -> np.ndarray:
        """(N,) 0 running, 1 frozen after a numerical blow-up, 2 frozen: no feasible pretension."""
        return self._np(self.layout.STATUS).astype(np.int64)

    @property
    def unstable(self) -> np.ndarray:
        """(N,) robots frozen after a numerical blow-up."""
        return self.status == UNSTABLE
