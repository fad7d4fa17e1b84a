"""Output paths checked before a run starts: a folder that can be made or written into, a file
that can be written (never a folder, a device or a pipe), a map prefix. Each failure is one
ConfigError naming the option and the path; nothing is created by the checks (a probe file is
made and removed at once where permissions alone cannot tell, as for root or a read-only mount).
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

from duckiesim.errors import ConfigError

NAME_MAX = 255  # bytes of one path component on Linux file systems
PATH_MAX = 4096


def _fail(option: str, path, why: str) -> ConfigError:
    return ConfigError(f"{option} {path}: {why}")


def _nearest_existing(path: Path) -> Path:
    current = path
    while not (current.exists() or current.is_symlink()):
        if current.parent == current:
            break
        current = current.parent
    return current


def _check_names(path: Path, option: str) -> None:
    text = os.fsencode(str(path))
    if len(text) >= PATH_MAX:
        raise _fail(option, str(path)[:60] + "...", f"path longer than {PATH_MAX - 1} bytes")
    for part in path.parts:
        if len(os.fsencode(part)) > NAME_MAX:
            raise _fail(option, path, f"a name longer than {NAME_MAX} bytes: {part[:40]}...")
    if "\x00" in str(path):
        raise _fail(option, repr(str(path)), "a path cannot hold a NUL character")


def _check_writable_folder(folder: Path, option: str, target) -> None:
    if not os.access(folder, os.W_OK | os.X_OK):
        raise _fail(option, target, f"folder {folder} is not writable")
    try:  # permissions can say yes where the file system says no (read-only mounts, /proc)
        handle, probe = tempfile.mkstemp(prefix=".duckiesim-probe-", dir=folder)
    except OSError as error:
        raise _fail(option, target, f"cannot write in {folder} ({error.strerror or errno.errorcode.get(error.errno)})"
                    ) from None
    os.close(handle)
    os.unlink(probe)


def _check_folder(path: Path, option: str, target) -> None:
    """``path`` is a writable folder or can be made as one; failures name ``target``."""
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise _fail(option, target, f"{path} is a file, not a folder" if path != target
                        else "exists and is not a folder")
        _check_writable_folder(path, option, target)
        return
    ancestor = _nearest_existing(path)
    if not ancestor.is_dir():
        raise _fail(option, target, f"{ancestor} is a file, not a folder")
    _check_writable_folder(ancestor, option, target)


def check_out_dir(path: str | Path, option: str = "--out") -> Path:
    """A folder for results: an existing writable folder, or one that can be created."""
    if not str(path).strip():
        raise ConfigError(f"{option}: empty path")
    path = Path(os.path.abspath(path))
    _check_names(path, option)
    _check_folder(path, option, path)
    return path


def check_out_file(path: str | Path, option: str) -> Path:
    """A file to write whole: absent or a regular file, in a folder that exists or can be made."""
    if not str(path).strip():
        raise ConfigError(f"{option}: empty path")
    if str(path).endswith(("/", os.sep)):
        raise _fail(option, path, "names a folder, not a file")
    path = Path(os.path.abspath(path))
    _check_names(path, option)
    if path.is_dir():
        raise _fail(option, path, "is a folder, not a file")
    if path.exists() and not path.is_file():
        raise _fail(option, path, "exists and is not a regular file")
    _check_folder(path.parent, option, path)
    return path


def check_prefix(prefix: str | Path, suffixes: tuple[str, ...], option: str = "--out") -> Path:
    """PREFIX for PREFIX.<suffix> files: a file name in a folder that exists or can be made."""
    text = str(prefix)
    if not text.strip() or text.endswith(("/", os.sep)) or Path(text).name in ("", ".", ".."):
        raise ConfigError(f"{option} {text!r}: PREFIX must end in a file name (e.g. maps/office)")
    path = Path(os.path.abspath(text))
    for suffix in suffixes:
        check_out_file(path.with_name(path.name + suffix), option)
    return path
