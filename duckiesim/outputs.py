"""Result files, always written whole: into a temporary file beside the target, then renamed.

An interrupted run therefore leaves either the previous file or the complete new one.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import yaml


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path | str, payload: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.chmod(temporary, 0o666 & ~_umask())  # mkstemp makes 0600; results are for sharing
        with os.fdopen(handle, "wb") as stream:
            stream.write(payload)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path | str, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: Path | str, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def write_yaml(path: Path | str, data: dict) -> None:
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False))


def write_npz(path: Path | str, **arrays) -> None:
    """np.savez_compressed into memory, then one atomic write (npz members carry no timestamps
    that vary between runs, so the same arrays give the same bytes)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


LOCK_NAME = ".duckiesim.lock"


@contextlib.contextmanager
def claim_run_folder(folder: Path, result_files: tuple[str, ...], overwrite: bool = False):
    """Hold ``folder`` for one run: no other duckiesim process may write there meanwhile (a lock
    file, released and removed at the end), and a previous run's results are never mixed with this
    one's: refused, or with ``overwrite`` removed first (other files in the folder are left alone)."""
    from duckiesim.errors import ConfigError

    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        handle = os.open(folder / LOCK_NAME, os.O_CREAT | os.O_RDWR, 0o644)
    except OSError as error:
        raise ConfigError(f"--out {folder}: cannot write there ({error.strerror})") from None
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"--out {folder}: another duckiesim run is writing there") from None
        previous = [name for name in result_files if (folder / name).exists()]
        if previous and not overwrite:
            raise ConfigError(f"--out {folder}: holds a previous run's results ({', '.join(previous)}); "
                              "use --overwrite to replace them, or another folder")
        for name in previous:
            (folder / name).unlink()
        yield folder
    finally:
        with contextlib.suppress(OSError):
            os.unlink(folder / LOCK_NAME)
        os.close(handle)
