"""What every ``cdpr-ti`` command shares: the consoles, the configuration options, error exits."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape

from cdpr_ti.config import PRESETS, Config, ConfigError, load_config

out = Console()
err = Console(stderr=True)

PresetOpt = Annotated[Optional[str], typer.Option("--preset", "-p", help=f"Start from a shipped preset: {', '.join(PRESETS)}.")]
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="TOML file (may name its own 'preset').")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", "-s", help="Override one field: section.field=value (repeatable).")]


def fail(problems: list[tuple[str, str]], code: int = 2):
    err.print("[bold red]invalid configuration[/]")
    for path, msg in problems:
        err.print(f"  [yellow]{escape(path)}[/]: {escape(msg)}")
    raise typer.Exit(code)


def load_agent(run: Path, which: str, missing_hint: str = ""):
    """``Agent.load(run, which)``, or exit with a message naming RUN_DIR or the config field that does not fit."""
    from cdpr_ti.agent import Agent
    from cdpr_ti.agent.policy import CONFIG_FILE

    try:
        return Agent.load(run, which=which)
    except FileNotFoundError as e:
        fail([("RUN_DIR", f"{e}{missing_hint}")])
    except ConfigError as e:
        fail([(f"{run}/{CONFIG_FILE}: {p}", m) for p, m in e.problems])
    except (RuntimeError, KeyError, ValueError) as e:
        fail([("RUN_DIR", f"{run}: the policy does not load with its config.toml ({e})")])


def check_output_path(option: str, path: Path | None) -> None:
    """Exit with a message naming ``option`` when a file cannot be written at ``path``."""
    if path is not None and (path.is_dir() or any(p.exists() and not p.is_dir() for p in path.parents)):
        fail([(option, f"cannot write a file at {path} (it is a folder, or a folder above it is a file)")])


def resolve(preset: str | None, config: Path | None, overrides: list[str] | None) -> Config:
    try:
        return load_config(preset=preset, path=config, overrides=overrides or [])
    except ConfigError as e:
        fail(e.problems)
