"""The one atomic file writer of the project: a file either keeps its old content or has the new one, never half.

A write goes to a temporary file with a unique name in the same folder (so two writers never share one), is
flushed and fsync'ed, renamed over the target, and the folder is fsync'ed so that the rename itself survives a
power cut. On any failure the temporary file is removed and the target is left as it was.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import Callable, Iterator


def fsync_folder(folder: Path) -> None:
    """Make the entries of ``folder`` (renames, new and removed files) durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A unique temporary path beside ``path`` for a library that writes files by name; on a clean exit of the
    block the file is fsync'ed and renamed to ``path``, on an error it is removed. Creates the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _new_temporary(path)
    try:
        yield tmp
        with tmp.open("rb+") as f:
            os.fsync(f.fileno())
        tmp.replace(path)
        fsync_folder(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: str | Path, write: Callable[[object], None]) -> Path:
    """Call ``write(f)`` on a binary file object and put what it wrote at ``path`` atomically."""
    path = Path(path)
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        write(f)
        f.flush()
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, creating its folder; a failed write leaves no temporary file."""
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` as UTF-8 to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode())


def atomic_torch_save(obj, path: str | Path) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (keep ``obj`` to tensors and plain Python values so that it loads
    with ``torch.load(weights_only=True)``)."""
    import torch

    return atomic_write(path, lambda f: torch.save(obj, f))


def append_durably(path: str | Path, data: bytes) -> None:
    """Append ``data`` to ``path`` and fsync it. A kill can leave a torn tail: readers must tolerate one."""
    with Path(path).open("ab") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _new_temporary(path: Path) -> Path:
    """Create an empty file with a unique name beside ``path`` (permissions as the umask says, like any new file)."""
    path = Path(path)
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            return tmp
        except FileExistsError:
            continue
