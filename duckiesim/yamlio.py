"""Reading a user's YAML file safely: bounded size, UTF-8 text, bounded nesting and bounded alias
expansion (a "billion laughs" file is a few hundred bytes that expand to billions of nodes once
anything walks or prints it), no structure that holds itself, every failure one line naming
the file. The limits are checked on the parse events before anything is built.

Numbers written ``1e-3`` (no dot) are read as numbers, as YAML 1.2 and ROS's yaml-cpp read them;
PyYAML's YAML 1.1 reads them as text.
"""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from duckiesim import limits
from duckiesim.errors import ConfigError, DuckiesimError


class YamlLimitError(yaml.YAMLError):
    """A document beyond the nesting or expansion limits."""


_Fast = getattr(yaml, "CSafeLoader", None) or yaml.SafeLoader  # libyaml's parser where PyYAML has it


class _Loader(_Fast):
    """The safe loader, reading ``1e-3`` as a number."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


def _check_limits(text: str) -> None:
    """Walk the document's parse events (nothing is built) and stop at the first limit: nesting
    deeper than MAX_YAML_DEPTH, more than MAX_YAML_NODES nodes with every alias expanded to the
    size of what it names, an alias inside the node it names (a structure that holds itself), or
    a key given twice in one mapping (YAML keeps the last one silently)."""
    open_nodes: list[list] = []  # [anchor, expanded size so far, keys seen or None, next is a key]
    sizes: dict[str, int] = {}  # anchor -> expanded size of its node
    total = 0
    for event in yaml.parse(text, Loader=_Fast):
        if isinstance(event, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
            if len(open_nodes) >= limits.MAX_YAML_DEPTH:
                raise YamlLimitError(f"nested more than {limits.MAX_YAML_DEPTH} levels deep at line "
                                     f"{event.start_mark.line + 1}")
            mapping = isinstance(event, yaml.MappingStartEvent)
            open_nodes.append([event.anchor, 1, set() if mapping else None, True])
            total += 1
            continue
        key = None
        if isinstance(event, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
            anchor, size, _, _ = open_nodes.pop()
            if anchor is not None:
                sizes[anchor] = size
        elif isinstance(event, yaml.ScalarEvent):
            size, key = 1, event.value
            total += 1
            if event.anchor is not None:
                sizes[event.anchor] = 1
        elif isinstance(event, yaml.AliasEvent):
            if any(node[0] == event.anchor for node in open_nodes):
                raise YamlLimitError(f"alias *{event.anchor} at line {event.start_mark.line + 1} is inside "
                                     f"the node it names (a structure that holds itself)")
            size = sizes.get(event.anchor, 1)  # an undefined alias: the loader says so
            total += size
        else:
            continue
        if open_nodes:
            parent = open_nodes[-1]
            parent[1] += size
            if parent[2] is not None:  # a mapping: keys and values alternate
                if parent[3] and key is not None and key != "<<":
                    if key in parent[2]:
                        raise YamlLimitError(f"key '{key[:60]}' given twice in one mapping (line "
                                             f"{event.start_mark.line + 1})")
                    parent[2].add(key)
                parent[3] = not parent[3]
        if total > limits.MAX_YAML_NODES:
            raise YamlLimitError(f"more than {limits.MAX_YAML_NODES:,} nodes with its aliases expanded (an alias "
                                 f"bomb, or a list too long?) near line {event.start_mark.line + 1}")


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text[:300] or type(error).__name__


def loads(text: str, source: str, error: type[DuckiesimError] = ConfigError):
    """Parse YAML text from ``source`` (a path or a label) within the limits."""
    try:
        _check_limits(text)
        return yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader subclass)
    except YamlLimitError as problem:
        raise error(f"{source}: YAML {problem}") from None
    except yaml.YAMLError as problem:
        if isinstance(problem, yaml.MarkedYAMLError) and "nesting depth" in str(problem.problem):
            raise error(f"{source}: YAML nested more than {limits.MAX_YAML_DEPTH} levels deep") from None
        if isinstance(problem, yaml.MarkedYAMLError) and problem.problem:
            mark = problem.problem_mark
            detail = problem.problem + (f" at line {mark.line + 1}, column {mark.column + 1}" if mark else "")
        else:
            detail = _one_line(problem)
        raise error(f"{source}: not valid YAML: {' '.join(detail.split())}") from None
    except RecursionError:
        raise error(f"{source}: YAML nested too deeply") from None
    except (ValueError, OverflowError, TypeError) as problem:  # e.g. an integer of 5,000 digits
        raise error(f"{source}: not valid YAML: {_one_line(problem)}") from None
    except MemoryError:
        raise error(f"{source}: YAML too large to load") from None


def read_text(path: Path | str, error: type[DuckiesimError] = ConfigError, what: str = "file",
              max_bytes: int = limits.MAX_YAML_BYTES) -> str:
    """A user's text file, whole: at most ``max_bytes``, UTF-8, one-line errors naming it."""
    path = Path(path)
    if not path.exists():
        raise error(f"{path}: {what} not found")
    if path.is_dir():
        raise error(f"{path}: is a folder, not a {what}")
    if not path.is_file():
        raise error(f"{path}: not a regular file" + (f" (a {what} must be one)" if what != "file" else ""))
    try:
        with open(path, "rb") as stream:
            data = stream.read(max_bytes + 1)
    except OSError as problem:
        raise error(f"{path}: cannot read {what} ({problem.strerror or _one_line(problem)})") from None
    if len(data) > max_bytes:
        raise error(f"{path}: {what} larger than {max_bytes // (1024 * 1024)} MB")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as problem:
        raise error(f"{path}: {what} is not UTF-8 text (byte 0x{data[problem.start]:02x} at offset "
                    f"{problem.start})") from None
    if "\x00" in text:
        raise error(f"{path}: {what} is binary, not text (NUL byte at offset {text.index(chr(0))})")
    return text


def load(path: Path | str, error: type[DuckiesimError] = ConfigError, what: str = "file"):
    """The YAML document in ``path`` (None for an empty file), within the limits."""
    return loads(read_text(path, error, what), str(path), error)
