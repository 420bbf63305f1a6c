"""Atomic file writes: write a temporary file beside the target, then rename it into place (never half a file)."""

from __future__ import annotations

from pathlib import Path


def temporary_beside(path: Path) -> Path:
    """The temporary name used while ``path`` is being written (same folder, so the rename is atomic)."""
    return path.with_name(path.name + ".tmp")


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, creating its folder; a failed write leaves no temporary file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_beside(path)
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())
