"""duckiesim: a MuJoCo testbed for 2D-laser localization against ground truth."""

__version__ = "0.1.0"
