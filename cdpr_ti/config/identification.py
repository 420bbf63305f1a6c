"""Configuration of `cdpr-ti identify` / `cdpr-ti reconstruct`: sensor noise, the estimator and the planner."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from cdpr_ti.config.schema import NonNegative, Positive, Section, Vec3


class Noise(Section):
    """The measurement noise of the drive data: the estimator weights by it; reconstruct (and identify --add-noise)
    adds it to simulated drives. Standard deviations, Gaussian, independent per sample unless said otherwise."""

    pose_mm: NonNegative = Field(1.0, description="Platform position noise per axis, mm.")
    angle_deg: NonNegative = Field(0.1, description="Platform orientation noise per Euler angle, deg.")
    tension: NonNegative = Field(0.5, description="Load-cell noise per sample, N.")
    tension_offset: NonNegative = Field(
        0.0, description="Std of a constant load-cell offset per rope (drawn once per robot), N."
    )
    rope_quantum: NonNegative = Field(
        0.0, description="Rope-length (encoder) quantization step of the rope commands, m (0: exact)."
    )
    seed: int = Field(0, description="Seed of the noise drawn onto simulated drives.")


class Planner(Section):
    """The model-based controller: straight paths in pose space to goal poses, a tension distribution along them,
    slowed where the feasible tension range narrows (too narrow for the damping tension of a faster speed)."""

    speed: Positive = Field(0.002, description="Cruise speed: the largest rope-length change per control step, m.")
    min_speed_fraction: Annotated[float, Field(gt=0, le=1)] = Field(
        0.2, description="The slowest speed tried where the range is narrow, as a fraction of speed (then: stop)."
    )
    ramp_time: Positive = Field(0.25, description="Time to reach the cruise speed from rest (and to stop), s.")
    duration: Positive = Field(20.0, description="Length of a hand-over drive to one goal, s.")
    goal_extent: Vec3 = Field(
        [0.4, 0.4, 0.2], description="Half-extents of the box of goal positions around Pos0 (reconstruct), m."
    )
    goal_grid: Annotated[int, Field(ge=2, le=9)] = Field(
        3, description="Goal positions per axis of that box (reconstruct: goal_grid^3 goals, orientation of Pos0)."
    )
    reach_tolerance: Positive = Field(
        0.01, description="A goal counts as reached when the drive ends valid within this distance of it, m."
    )
    tension_margin: NonNegative = Field(
        0.0, description="Extra margin inside [F_min, F_max] on top of mechanism.pretension_margin for the planned "
        "tensions, N: room for the error of the believed geometry (a 1 mm rope-length error is k x 1 mm = 10 N)."
    )


class RopeModel(Section):
    """The rope laws and dampings `cdpr-ti identify --rope-model` fits: every law with every damping, the lowest
    fit cost wins, and its damping is refined between its neighbours (a parabola in log c)."""

    laws: Annotated[list[Literal["geometric", "elongation"]], Field(min_length=1, max_length=2)] = Field(
        ["geometric", "elongation"], description="Readings of the rope damping tried (simulation.damping_rate).")
    damping: Annotated[list[Positive], Field(min_length=1, max_length=20)] = Field(
        [100.0, 200.0, 500.0, 1000.0, 2000.0], description="Rope dampings c tried, N s/m (ascending).")

    @model_validator(mode="after")
    def _distinct(self) -> RopeModel:
        if any(b <= a for a, b in zip(self.damping, self.damping[1:])):
            raise ValueError(f"rope_model.damping {self.damping} must be strictly ascending")
        if len(set(self.laws)) < len(self.laws):
            raise ValueError(f"rope_model.laws {self.laws} names a law twice")
        return self


class Identification(Section):
    """Least-squares identification of anchors and rope offsets from drives (`cdpr-ti identify`)."""

    noise: Noise = Field(default_factory=Noise)
    loss: Literal["linear", "soft_l1", "huber", "cauchy"] = Field(
        "soft_l1", description="Robust loss of scipy.optimize.least_squares on the whitened residuals."
    )
    loss_scale: Positive = Field(3.0, description="Where the robust loss turns over, in standard deviations.")
    force_balance: bool = Field(
        True, description="Also fit the force balance (tensions, pose, accelerations from the poses -> wrench)."
    )
    stiffness: bool = Field(False, description="Also identify the rope stiffness k (else mechanism.rope_stiffness).")
    prior_std: Positive = Field(
        0.15, description="Std of the prior on each anchor coordinate around the nominal mechanism.anchors, m (keeps "
        "directions the drives do not observe near the nominal design instead of wandering off)."
    )
    model_floor: Positive = Field(
        1.0e-5, description="Rope-length error of the model itself, m, added to the noise (keeps noise-free fits weighted)."
    )
    min_elongation: NonNegative = Field(
        1.0e-3, description="Rope samples whose integrated elongation is below this (near slack, where the rope law "
        "is clipped) leave the kinematic relation, with the following five rope time constants, m."
    )
    force_floor: Positive = Field(0.2, description="Force-balance error of the model itself, N.")
    smoothing: Annotated[int, Field(ge=5, le=51)] = Field(
        11, description="Window (points, odd) of the Savitzky-Golay fit that gives accelerations from the poses."
    )
    covariance: Literal["sandwich", "jacobian"] = Field(
        "sandwich", description="Parameter covariance: 'sandwich' (Newey-West over each drive's residuals as they are: "
        "correlated in time, model error included) or 'jacobian' (s^2 (J^T J)^-1: independent residuals as modelled)."
    )
    hac_lags: Annotated[int, Field(ge=0, le=1000)] = Field(
        0, description="Newey-West bandwidth of the sandwich covariance, points (0: the longer of the "
        "Savitzky-Golay window and three rope time constants c/k)."
    )
    warn_std: Positive = Field(0.005, description="Warn when a parameter's standard deviation exceeds this, m.")
    max_points: Annotated[int, Field(ge=10)] = Field(
        4000, description="At most this many valid points per robot enter the fit (evenly thinned), to bound the cost."
    )
    evaluate_planner: bool = Field(
        False, description="`cdpr-ti evaluate` with agents also drives the planner toward each agent's target with "
        "the true anchors and with the anchors identified from the agents' (noisy) drives."
    )
    planner: Planner = Field(default_factory=Planner)
    rope_model: RopeModel = Field(default_factory=RopeModel)
