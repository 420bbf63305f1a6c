"""Taichi start-up: the arch is always chosen explicitly (a bare ``ti.gpu`` segfaults without a GPU)."""

from __future__ import annotations

import contextlib
import io
import os
import tempfile

import taichi as ti
import torch

_initialized: tuple[str, bool] | None = None


def resolve_arch(arch: str) -> str:
    """'cpu' | 'cuda' | 'auto' -> 'cpu' or 'cuda'. 'auto' asks torch whether a CUDA device exists."""
    if arch == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if arch == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("simulation.arch = 'cuda' but no CUDA device is visible; use 'cpu' or 'auto'")
    return arch


def init_taichi(arch: str, fast_math: bool = False) -> str:
    """Initialise Taichi once per process; returns the resolved arch ('cpu' or 'cuda').

    Taichi holds one runtime per process: asking later for another arch or fast_math setting is an error.
    The offline kernel cache goes to ``$CDPR_TI_CACHE`` or a per-user temporary directory.
    """
    global _initialized
    resolved = resolve_arch(arch)
    key = (resolved, fast_math)
    if _initialized is not None:
        if _initialized != key:
            raise RuntimeError(
                f"Taichi already runs with arch={_initialized[0]}, fast_math={_initialized[1]} in this process; "
                f"cannot switch to arch={resolved}, fast_math={fast_math}"
            )
        return resolved
    cache = os.environ.get("CDPR_TI_CACHE") or os.path.join(tempfile.gettempdir(), f"cdpr_ti_cache_{os.getuid()}")
    with contextlib.redirect_stdout(io.StringIO()):  # Taichi prints "Starting on arch=..."
        ti.init(
            arch=ti.cuda if resolved == "cuda" else ti.cpu,
            default_fp=ti.f64,
            fast_math=fast_math,
            offline_cache=True,
            offline_cache_file_path=cache,
            log_level=ti.WARN,
        )
    _initialized = key
    return resolved
