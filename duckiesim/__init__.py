"""duckiesim: a MuJoCo testbed for 2D-laser localization against ground truth.

The public API (imported on first use, so ``import duckiesim.localization`` stays free of the
simulator)::

    import duckiesim
    config = duckiesim.load_config("my.yaml")            # or duckiesim.RunConfig(...)
    result = duckiesim.run(config, out="out/mine", localizer=MyLocalizer)  # a class, factory or object
    result.metrics["ate_rmse_m"]

A localizer implements ``duckiesim.Localizer`` (reset, step(Measurement) -> Estimate, counters,
drawables) and is built from a ``LocalizerContext``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "run": ("duckiesim.runner", "run"),
    "prepare": ("duckiesim.runner", "prepare"),
    "execute": ("duckiesim.runner", "execute"),
    "RunResult": ("duckiesim.runner", "RunResult"),
    "RunConfig": ("duckiesim.config", "RunConfig"),
    "load_config": ("duckiesim.config", "load_run_config"),
    "Localizer": ("duckiesim.localization.base", "Localizer"),
    "LocalizerContext": ("duckiesim.localization.base", "LocalizerContext"),
    "LocalizationMap": ("duckiesim.localization.base", "LocalizationMap"),
    "Measurement": ("duckiesim.localization.base", "Measurement"),
    "SensorDescription": ("duckiesim.localization.base", "SensorDescription"),
    "Estimate": ("duckiesim.localization.base", "Estimate"),
    "Drawables": ("duckiesim.localization.base", "Drawables"),
    "Driver": ("duckiesim.trajectories", "Driver"),
    "RouteDriver": ("duckiesim.trajectories", "RouteDriver"),
    "available_localizers": ("duckiesim.localization.registry", "available"),
    "DuckiesimError": ("duckiesim.errors", "DuckiesimError"),
    "ConfigError": ("duckiesim.errors", "ConfigError"),
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'duckiesim' has no attribute {name!r}")
    module, attribute = _EXPORTS[name]
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__():
    return sorted(__all__)
