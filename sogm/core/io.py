"""Atomic file writes: an interrupted run never leaves a half file that looks complete."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from sogm.core.errors import SogmError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it is renamed onto `path`, on error removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; finished files get the usual permissions
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def remove_stale_temporaries(folder: str | Path) -> int:
    """Remove what atomic_path leaves behind when its process is killed (`.NAME.<random>.tmp.SUFFIX`), so that a
    resumed stage does not carry it along. -> how many were removed."""
    removed = 0
    for p in Path(folder).glob(".*.tmp*"):
        if p.is_file():
            p.unlink()
            removed += 1
    return removed


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: str | Path, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def save_npy(path: str | Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, array)


def save_npz(path: str | Path, **arrays) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


def read_input_bytes(path: str | Path) -> bytes:
    """The bytes of an input file; a missing, unreadable or empty file raises SogmError naming it."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SogmError("file not found", path) from None
    except OSError as e:
        raise SogmError(f"cannot read: {e.strerror}", path) from None
    if not data:
        raise SogmError("empty file", path)
    return data


def file_sha256(path: Path, what: str) -> str:
    """The hex sha256 of a file's content (a run records it to refuse a file changed in place); `what` names the
    file in the error."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as e:
        raise SogmError(f"cannot read the {what}: {e.strerror}", path) from None
