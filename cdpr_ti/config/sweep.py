"""The sweep file of ``cdpr-ti sweep``: a base configuration, axes over its fields, what each trial runs.

A sweep file is TOML::

    [base]                       # the same configuration as everywhere: preset, file, overrides, inline sections
    preset = "paper"
    [base.overrides]
    "training.total_steps" = 200000
    [base.training]              # inline sections merge like a config file's
    num_envs = 32

    [[axes]]                     # grid (default): one dimension of the product
    field = "environment.target"
    values = [[0.8, 0.0, 0.75], [0.0, 0.8, 0.75]]
    [[axes]]
    field = "training.seed"      # the seed as an axis gives repeats; the summary averages over it
    values = [0, 1, 2]
    [[axes]]                     # zip: the axes of one group move together (one dimension)
    kind = "zip"
    group = "lr"
    field = "agent.actor_lr"
    values = [1e-4, 3e-4]
    [[axes]]                     # random: all random axes together are one dimension of random.samples draws
    kind = "random"
    field = "agent.tau"
    low = 1e-3
    high = 1e-2
    log = true

    [random]
    samples = 4
    seed = 0

    [trial]
    run = "train_evaluate"       # "train" | "evaluate" | "train_evaluate"

Besides the configuration's own fields, two robot fields move the nominal anchors of a trial (they exist only in
sweeps): ``robot.offset`` (m, [dx, dy, dz] added to every nominal anchor: the anchor cubes' centres move) and
``robot.rotate_deg`` (every nominal anchor turned about the world z axis, deg; the platform is not turned, so
this makes another robot, which an agent sees without any coordinate transform; a turn after which the nominal
anchors no longer hold the platform is refused by name before anything runs). ``evaluation.rotate_deg`` instead
turns whole robots and lets the agent see them through the turned frame (the paper's transform).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from cdpr_ti.config.loader import PRESETS, ConfigError

ROBOT_FIELDS = ("robot.offset", "robot.rotate_deg")
SEED_FIELD = "training.seed"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Base(_Section):
    """The configuration every trial starts from: preset, then file, then inline sections, then overrides."""

    preset: str | None = Field(None, description=f"A shipped preset: {', '.join(PRESETS)} (default: the file's, else paper).")
    config: Path | None = Field(None, description="A configuration TOML file; a relative path is read from the sweep file's folder.")
    overrides: dict[str, Any] = Field(default_factory=dict, description='{"section.field" = value} set after everything else.')
    mechanism: dict[str, Any] | None = None
    randomization: dict[str, Any] | None = None
    simulation: dict[str, Any] | None = None
    environment: dict[str, Any] | None = None
    reward: dict[str, Any] | None = None
    compensator: dict[str, Any] | None = None
    agent: dict[str, Any] | None = None
    training: dict[str, Any] | None = None
    evaluation: dict[str, Any] | None = None

    def inline(self) -> dict[str, dict]:
        """The inline configuration sections that were given."""
        names = ("mechanism", "randomization", "simulation", "environment", "reward", "compensator", "agent",
                 "training", "evaluation")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}


class Axis(_Section):
    """One swept configuration field."""

    field: str = Field(description="Dotted configuration field, e.g. training.seed, or robot.offset / robot.rotate_deg.")
    kind: Literal["grid", "zip", "random"] = Field("grid", description="grid: own dimension; zip: moves with its group; random: drawn.")
    values: list[Any] | None = Field(None, description="grid / zip: the values; random: draw among them (instead of low/high).")
    group: str = Field("zip", description="zip: axes of the same group move together (equal numbers of values).")
    low: float | None = Field(None, description="random: lower end of the uniform draw.")
    high: float | None = Field(None, description="random: upper end of the uniform draw.")
    log: bool = Field(False, description="random: draw uniformly in log(value) (low > 0).")
    integer: bool = Field(False, description="random: round the draw to an integer.")

    @model_validator(mode="after")
    def _values_or_range(self) -> Axis:
        if self.kind != "random" or self.values is not None:
            if not self.values:
                raise ValueError(f"axis {self.field}: give a non-empty list of values")
            return self
        if self.low is None or self.high is None:
            raise ValueError(f"axis {self.field}: a random axis needs values = [...] or low and high")
        if not self.low <= self.high:
            raise ValueError(f"axis {self.field}: need low <= high, got {self.low} > {self.high}")
        if self.log and self.low <= 0:
            raise ValueError(f"axis {self.field}: log = true needs low > 0, got {self.low}")
        return self


class RandomDraw(_Section):
    samples: Annotated[int, Field(ge=1, le=100_000)] = Field(1, description="Points drawn for the random axes together.")
    seed: int = Field(0, description="Seed of the draws (the plan is the same for the same seed).")


class Trial(_Section):
    """What each trial runs."""

    run: Literal["train", "evaluate", "train_evaluate"] = Field(
        "train", description="train; evaluate an existing agent; or train, then evaluate on held-out robots (evaluation.*).")
    agent: Path | None = Field(None, description="run = evaluate: the run directory of the agent (relative: from the sweep file).")
    policy: Literal["best", "last"] = Field("best", description="Which policy of a run is evaluated.")
    interrupted: Literal["resume", "restart"] = Field(
        "resume", description="--resume: continue an interrupted training from its checkpoint, or train it again from "
        "the start (bit-identical to an uninterrupted run).")
    fresh_process: bool = Field(
        False, description="Run every trial in a process of its own (else a worker runs trials one after another and "
        "Taichi compiles its kernels once per worker).")
    cpus: Annotated[float, Field(gt=0)] = Field(1.0, description="CPU cores per trial (threads of torch and Taichi; Ray resources).")
    gpus: Annotated[float, Field(ge=0)] = Field(0.0, description="Ray: GPU fraction per trial.")

    @model_validator(mode="after")
    def _agent_for_evaluate(self) -> Trial:
        if self.run == "evaluate" and self.agent is None:
            raise ValueError("trial.agent: run = 'evaluate' needs the run directory of a trained agent")
        return self


class Report(_Section):
    metrics: list[str] | None = Field(None, description="Metrics in the summary and the PNG (default: every main metric).")


class SweepFile(_Section):
    base: Base = Field(default_factory=Base)
    axes: list[Axis] = Field(default_factory=list)
    random: RandomDraw = Field(default_factory=RandomDraw)
    trial: Trial = Field(default_factory=Trial)
    report: Report = Field(default_factory=Report)
    workers: Annotated[int, Field(ge=1)] | None = Field(None, description="Parallel trials (default: cores / trial.cpus).")

    @model_validator(mode="after")
    def _consistent(self) -> SweepFile:
        fields = [a.field for a in self.axes]
        twice = sorted({f for f in fields if fields.count(f) > 1})
        if twice:
            raise ValueError(f"axes: {', '.join(twice)} swept more than once")
        groups: dict[str, int] = {}
        for a in self.axes:
            if a.kind == "zip":
                n = groups.setdefault(a.group, len(a.values))
                if n != len(a.values):
                    raise ValueError(f"axes: zip group {a.group!r} needs equal numbers of values ({n} and {len(a.values)} "
                                     f"for {a.field})")
        return self


def _problems(err: ValidationError) -> list[tuple[str, str]]:
    """(field path, message) per validation error; an unknown key lists the keys allowed where it stands."""
    problems = []
    for e in err.errors():
        loc = [str(p) for p in e["loc"]]
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            model: Any = SweepFile
            for part in (p for p in loc[:-1] if not p.isdigit()):
                ann = model.model_fields[part].annotation if part in getattr(model, "model_fields", {}) else None
                ann = getattr(ann, "__args__", [ann])[0] if getattr(ann, "__origin__", None) is list else ann
                model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
            msg = "unknown key" + (f" (allowed here: {', '.join(model.model_fields)})" if model else "")
        elif e["type"] not in ("value_error", "missing") and "input" in e:
            msg += f" (got {e['input']!r})"
        problems.append((".".join(loc) or "sweep", msg))
    return problems


def load_sweep(path: str | Path) -> SweepFile:
    """Read and validate a sweep file; relative paths in it are made relative to its folder.

    Raises :class:`ConfigError` with every problem named by its field path."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError([("SWEEP", f"no such file: {path}")])
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError([("SWEEP", f"{path} is not valid TOML: {err}")]) from None
    try:
        sweep = SweepFile.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_problems(err)) from None
    here = path.resolve().parent
    if sweep.base.config is not None and not sweep.base.config.is_absolute():
        sweep.base.config = here / sweep.base.config
    if sweep.trial.agent is not None and not sweep.trial.agent.is_absolute():
        sweep.trial.agent = here / sweep.trial.agent
    return sweep
