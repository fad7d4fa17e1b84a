"""Parameter sweeps of a scenario file (``sweep:``) and the statistics of their cells.

A sweep sets config keys, named by their dotted path (``simulation.encoders.slip``,
``robot_args.laser_stddev``, ``localization.min_correspondences``), to the values of a grid (every
combination) or of random samples drawn from one seeded generator::

    sweep:
      grid:                                # every combination: 3 x 2 cells
        robot_args.laser_stddev: ["0.005", "0.01", "0.02"]
        simulation.encoders.slip: [0.0, 0.02]
      plot: [ate_rmse_m, nees_mean]        # summary.png's rows (default: the first two columns)

    sweep:
      random:
        samples: 20
        seed: 7                            # the sweep's own generator (not the runs' seeds)
        keys:
          simulation.encoders.slip: {uniform: [0.0, 0.05]}
          simulation.encoders.noise_stddev_per_rad: {log_uniform: [0.001, 0.1]}
          robot_args.laser_stddev: {choice: ["0.005", "0.01"]}
          localization.min_correspondences: {integers: [20, 80]}     # both ends included

Each cell runs every variant with every seed; a cell's values override the shared settings and
the variant's. A run's folder is ``<variant>/<cell>/seed<N>`` (``<cell>/seed<N>`` when the file
has no variants). The numerical part (cells, mean / std / 95% confidence interval) has no plotting.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from duckiesim.config import show
from duckiesim.errors import ConfigError

SWEEP_KEYS = ("grid", "random", "plot")
RANDOM_KEYS = ("samples", "seed", "keys")
DISTRIBUTIONS = ("uniform", "log_uniform", "integers", "choice")
MAX_CELL_NAME = 64
_UNSAFE = re.compile(r"[^A-Za-z0-9_.+=,-]")
KEY_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


@dataclass(frozen=True)
class Cell:
    name: str  # a folder name
    values: tuple[tuple[str, object], ...]  # (dotted key, value), in the sweep's key order

    def override(self) -> dict:
        """The cell's values as a nested settings mapping (``a.b: 1`` -> ``{a: {b: 1}}``)."""
        nested: dict = {}
        for key, value in self.values:
            parts = key.split(".")
            node = nested
            for part in parts[:-1]:
                node = node.setdefault(part, {})
            node[parts[-1]] = value
        return nested


@dataclass(frozen=True)
class Sweep:
    mode: str  # grid | random
    keys: tuple[str, ...]
    cells: tuple[Cell, ...]
    plot: tuple[str, ...]  # metrics drawn in summary.png (empty: the scenario's first two columns)


def _check_key(key, where: str) -> str:
    if not isinstance(key, str) or not KEY_PATH.fullmatch(key):
        raise ConfigError(f"{where}: {show(key)} is not a settings key (dotted names: simulation.encoders.slip)")
    if key == "seed":
        raise ConfigError(f"{where}: seed is set by 'seeds', not swept")
    return key


def _plain(value, where: str):
    """A swept value: a YAML scalar (or list of scalars), finite."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        if not math.isfinite(value):
            raise ConfigError(f"{where}: {show(value)} is not a finite number")
        return value
    if isinstance(value, list) and all(isinstance(v, (int, float, str)) and not isinstance(v, bool) for v in value):
        return value
    raise ConfigError(f"{where}: a swept value is a number, text, true/false or a list of numbers, not {show(value)}")


def _short_keys(keys: tuple[str, ...]) -> dict[str, str]:
    """Each key's last part, unless two keys share it (then the whole key)."""
    lasts = [key.rsplit(".", 1)[-1] for key in keys]
    return {key: last if lasts.count(last) == 1 else key for key, last in zip(keys, lasts)}


def _text(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return "+".join(_text(v) for v in value)
    return str(value).lower() if isinstance(value, bool) else str(value)


def _name_cells(keys: tuple[str, ...], rows: list[tuple], prefix: str) -> tuple[Cell, ...]:
    short = _short_keys(keys)
    names = [",".join(f"{short[key]}={_text(value)}" for key, value in zip(keys, row)) for row in rows]
    names = [_UNSAFE.sub("_", name).lstrip(".") for name in names]
    width = len(str(len(rows) - 1))
    if len(set(names)) != len(names) or any(not name or len(name) > MAX_CELL_NAME for name in names):
        names = [f"{prefix}{index:0{width}d}" for index in range(len(rows))]
    return tuple(Cell(name, tuple(zip(keys, row))) for name, row in zip(names, rows))


def _grid(spec, where: str) -> tuple[tuple[str, ...], tuple[Cell, ...]]:
    if not isinstance(spec, dict) or not spec:
        raise ConfigError(f"{where}: grid is a mapping of settings keys to lists of values")
    keys, value_lists = [], []
    for key, values in spec.items():
        keys.append(_check_key(key, f"{where}: grid"))
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}: grid: {key}: a non-empty list of values, not {show(values)}")
        plain = [_plain(value, f"{where}: grid: {key}") for value in values]
        if len({repr(v) for v in plain}) != len(plain):
            raise ConfigError(f"{where}: grid: {key}: a value is given more than once")
        value_lists.append(plain)
    count = math.prod(len(values) for values in value_lists)
    from duckiesim import limits

    if count > limits.MAX_SCENARIO_RUNS:
        raise ConfigError(f"{where}: grid: {count:,} cells is more than the {limits.MAX_SCENARIO_RUNS:,} runs a "
                          f"scenario may have")
    rows = [()]
    for values in value_lists:
        rows = [row + (value,) for row in rows for value in values]
    return tuple(keys), _name_cells(tuple(keys), rows, "cell")


def _draw(rng: np.random.Generator, distribution: dict, where: str):
    (kind, argument), = distribution.items()
    if kind == "choice":
        return argument[int(rng.integers(len(argument)))]
    low, high = argument
    if kind == "uniform":
        return float(rng.uniform(low, high))
    if kind == "log_uniform":
        return float(math.exp(rng.uniform(math.log(low), math.log(high))))
    return int(rng.integers(low, high, endpoint=True))


def _check_distribution(key: str, spec, where: str) -> dict:
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise ConfigError(f"{where}: {key}: one of {{uniform: [LOW, HIGH]}}, {{log_uniform: [LOW, HIGH]}}, "
                          f"{{integers: [LOW, HIGH]}}, {{choice: [VALUES]}}; not {show(spec)}")
    (kind, argument), = spec.items()
    if kind == "choice":
        if not isinstance(argument, list) or not argument:
            raise ConfigError(f"{where}: {key}: choice is a non-empty list of values")
        return {kind: [_plain(value, f"{where}: {key}") for value in argument]}
    numbers = isinstance(argument, list) and len(argument) == 2 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in argument)
    if not numbers or argument[0] > argument[1]:
        raise ConfigError(f"{where}: {key}: {kind} is [LOW, HIGH], two finite numbers with LOW <= HIGH; not "
                          f"{show(argument)}")
    if kind == "log_uniform" and argument[0] <= 0:
        raise ConfigError(f"{where}: {key}: log_uniform needs LOW > 0, not {show(argument[0])}")
    if kind == "integers" and not all(isinstance(v, int) for v in argument):
        raise ConfigError(f"{where}: {key}: integers takes two integers, not {show(argument)}")
    return {kind: list(argument)}


def _random(spec, where: str) -> tuple[tuple[str, ...], tuple[Cell, ...]]:
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: random is a mapping with samples, seed and keys")
    for key in spec:
        if key not in RANDOM_KEYS:
            raise ConfigError(f"{where}: random: unknown key {show(key)} (known: {', '.join(RANDOM_KEYS)})")
    samples, seed, distributions = spec.get("samples"), spec.get("seed", 0), spec.get("keys")
    from duckiesim import limits

    if not isinstance(samples, int) or isinstance(samples, bool) or not 1 <= samples <= limits.MAX_SCENARIO_RUNS:
        raise ConfigError(f"{where}: random: samples is a whole number from 1 to {limits.MAX_SCENARIO_RUNS:,}, "
                          f"not {show(samples)}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{where}: random: seed is a whole number >= 0, not {show(seed)}")
    if not isinstance(distributions, dict) or not distributions:
        raise ConfigError(f"{where}: random: keys is a mapping of settings keys to distributions")
    keys = tuple(_check_key(key, f"{where}: random: keys") for key in distributions)
    checked = {key: _check_distribution(key, distributions[key], f"{where}: random: keys") for key in keys}
    rng = np.random.default_rng(seed)
    rows = [tuple(_draw(rng, checked[key], where) for key in keys) for _ in range(samples)]
    width = len(str(samples - 1))
    return keys, tuple(Cell(f"sample{index:0{width}d}", tuple(zip(keys, row))) for index, row in enumerate(rows))


def parse_sweep(spec, where: str) -> Sweep:
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: sweep is a mapping with 'grid' or 'random' (and 'plot')")
    for key in spec:
        if key not in SWEEP_KEYS:
            raise ConfigError(f"{where}: sweep: unknown key {show(key)} (known: {', '.join(SWEEP_KEYS)})")
    if ("grid" in spec) == ("random" in spec):
        raise ConfigError(f"{where}: sweep has 'grid' (every combination) or 'random' (samples), one of them")
    mode = "grid" if "grid" in spec else "random"
    keys, cells = (_grid if mode == "grid" else _random)(spec[mode], f"{where}: sweep")
    plot = spec.get("plot", [])
    if not isinstance(plot, list) or not all(isinstance(name, str) for name in plot):
        raise ConfigError(f"{where}: sweep: plot is a list of metric names")
    return Sweep(mode, keys, cells, tuple(plot))


# --- statistics of a cell's runs ---

def mean_std_ci95(values) -> dict:
    """Mean, sample standard deviation and the half-width of the 95% confidence interval of the
    mean (Student's t with n - 1 degrees of freedom); std and ci95 are None for one value."""
    numbers = np.asarray([v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)
                          and math.isfinite(v)], dtype=float)
    count = int(numbers.size)
    if count == 0:
        return {"n": 0, "mean": None, "std": None, "ci95": None}
    if count == 1:
        return {"n": 1, "mean": float(numbers[0]), "std": None, "ci95": None}
    from scipy.stats import t

    std = float(np.std(numbers, ddof=1))
    return {"n": count, "mean": float(np.mean(numbers)), "std": std,
            "ci95": float(t.ppf(0.975, count - 1) * std / math.sqrt(count))}
