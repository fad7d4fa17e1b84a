"""What a real planar laser does that the ideal one does not, and the sensor profiles (numpy only).

Every effect is a knob of ``LaserEffects`` whose default is off, so the ideal laser (Gazebo's: one
instant per scan, Gaussian range noise) stays the default and every existing figure with it:
- the sweep in time: a spinning mirror casts beam i at its own instant, the last one at the
  scan's end, so a moving robot bends its own scan (motion distortion);
- latency: the scan is stamped ``latency_s`` after its last beam was cast (the localizer is not
  told: it is the delay no driver reports);
- range noise growing with range (``range_noise_per_m``) and with the incidence angle;
- returns lost: by incidence (fading from ``dropout_incidence_deg`` to none at 90 deg), by the
  surface's reflectivity against the range (``detection_range_10pct_m``: a 10%-reflective target is
  seen out to there, a brighter one farther, as a datasheet gives it; a return's power goes as
  reflectivity x cos(incidence) / range^2), and by per-surface dropouts (dark, absorbing paint);
- transparent surfaces (glass) that pass the beam, returning only near normal incidence;
- mixed pixels at depth edges (a beam straddling a foreground edge returns a range in between);
- spurious short returns (dust, a hair on the window);
- angular jitter (the mirror's encoder: each beam leaves slightly off its nominal angle);
- no return as ``+inf`` (REP 117) or as ``range_max`` (as many drivers report it).

``PROFILES`` are named sensors: ``ideal`` (the robot's own description, no effects), ``realistic``
(the robot's own fan with every effect at the sizes below), three sensor classes users have, each
with the datasheet figures it follows, and ``sick-lms-intel``, the SICK-like unit with the effects
fitted to the real Intel lab log; a profile sets the beams, rate and range too.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
from dataclasses import dataclass

import numpy as np

from duckiesim.errors import ConfigError

REFERENCE_REFLECTIVITY = 0.1  # datasheets give the range at which a 10%-reflective target is seen
DETECTION_SOFTNESS = 0.05  # detection fades over +-5% of the detection range, not at a cliff
SPECULAR_DEG = 15.0  # a transparent surface returns only this close to normal incidence
NO_RETURN_CODES = ("inf", "max")


@dataclass(frozen=True)
class Material:
    """How the laser sees the world geoms whose names match ``geoms`` (fnmatch patterns, e.g. 'glass*')."""

    geoms: str
    reflectivity: float = 0.5  # diffuse reflectance, 0-1 (white paper 0.9, black rubber 0.05)
    transparent: bool = False  # glass: the beam passes, returning only near normal incidence
    dropout: float = 0.0  # probability a return from it is lost anyway (dark, absorbing surfaces)

    def __post_init__(self):
        if not isinstance(self.geoms, str) or not self.geoms.strip():
            raise ConfigError("laser_effects.materials: geoms must be a name pattern such as 'glass*'")
        _check_share(f"laser_effects.materials '{self.geoms}': reflectivity", self.reflectivity, low_open=True)
        _check_share(f"laser_effects.materials '{self.geoms}': dropout", self.dropout)


@dataclass(frozen=True)
class LaserEffects:
    """The effects a scan goes through (module docstring); every default is the ideal laser's."""

    sweep: bool = False
    # the share of the scan period the fan takes; None: fan / full turn (a mirror turning once a scan)
    sweep_fraction: float | None = None
    latency_s: float = 0.0
    range_noise_per_m: float = 0.0  # stddev added per metre of range, m/m (on top of the description's)
    incidence_noise: float = 0.0  # stddev x (1 + this x (1 / cos(incidence) - 1))
    dropout_incidence_deg: float = 90.0  # returns fade beyond this incidence, none left at 90 deg
    detection_range_10pct_m: float | None = None  # None: every surface is seen out to range_max
    default_reflectivity: float = 0.5  # of world geoms no material names
    materials: tuple[Material, ...] = ()
    mixed_pixel_probability: float = 0.0  # per beam at a depth edge
    mixed_pixel_edge_m: float = 0.3  # a jump between neighbouring beams this large is an edge
    short_return_probability: float = 0.0  # per beam
    angular_jitter_deg: float = 0.0  # 1 sigma
    no_return: str = "inf"  # "inf" (REP 117) or "max" (range_max, as many drivers report it)

    def __post_init__(self):
        where = "laser_effects"
        if self.sweep_fraction is not None:
            _check_share(f"{where}.sweep_fraction", self.sweep_fraction, low_open=True)
        _check_range(f"{where}.latency_s", self.latency_s, 0.0, 1.0, "s")
        _check_range(f"{where}.range_noise_per_m", self.range_noise_per_m, 0.0, 1.0, "m per m")
        _check_range(f"{where}.incidence_noise", self.incidence_noise, 0.0, 100.0, "")
        _check_range(f"{where}.dropout_incidence_deg", self.dropout_incidence_deg, 0.0, 90.0, "deg")
        if self.detection_range_10pct_m is not None:
            _check_range(f"{where}.detection_range_10pct_m", self.detection_range_10pct_m, 0.0, 1e4, "m", low_open=True)
        _check_share(f"{where}.default_reflectivity", self.default_reflectivity, low_open=True)
        _check_share(f"{where}.mixed_pixel_probability", self.mixed_pixel_probability)
        _check_range(f"{where}.mixed_pixel_edge_m", self.mixed_pixel_edge_m, 0.0, 1e4, "m", low_open=True)
        _check_share(f"{where}.short_return_probability", self.short_return_probability)
        if self.short_return_probability + self.mixed_pixel_probability > 1.0:  # (they share one draw)
            raise ConfigError(f"{where}: short_return_probability + mixed_pixel_probability must be at most 1, "
                              f"not {self.short_return_probability + self.mixed_pixel_probability:g}")
        _check_range(f"{where}.angular_jitter_deg", self.angular_jitter_deg, 0.0, 5.0, "deg")
        if self.no_return not in NO_RETURN_CODES:
            raise ConfigError(f"{where}.no_return must be one of {', '.join(NO_RETURN_CODES)}, not {self.no_return!r}")

    @property
    def active(self) -> bool:
        return self != IDEAL

    def material_of(self, geom_name: str) -> Material | None:
        """The first material whose pattern matches a geom's name (None: the default surface)."""
        for material in self.materials:
            if fnmatch.fnmatchcase(geom_name, material.geoms):
                return material
        return None


def _check_range(name, value, low, high, unit, low_open=False):
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not number or not math.isfinite(value) or value > high or value < low or (low_open and value == low):
        bracket = "(" if low_open else "["
        raise ConfigError(f"{name} must be a number in {bracket}{low:g}, {high:g}] {unit}".rstrip() + f", not {value!r}")


def _check_share(name, value, low_open=False):
    _check_range(name, value, 0.0, 1.0, "", low_open)


IDEAL = LaserEffects()


@dataclass(frozen=True)
class SensorProfile:
    """A named sensor: its fan, rate, range and noise (None: the robot's own) and its effects."""

    name: str
    summary: str
    effects: LaserEffects
    samples: int | None = None
    angle_min: float | None = None
    angle_max: float | None = None
    range_min: float | None = None
    range_max: float | None = None
    range_resolution: float | None = None
    noise_stddev: float | None = None
    update_rate: float | None = None

    def apply(self, laser):
        """A ``scan.LaserSpec`` with this profile's figures (its mount and names kept)."""
        changes = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                   if f.name not in ("name", "summary", "effects") and getattr(self, f.name) is not None}
        return dataclasses.replace(laser, **changes)


# The `realistic` sizes, each a typical figure of an indoor time-of-flight scanner, not one unit's:
# 1 cm + 0.5 cm per 10 m of noise, 20% more at 60 deg incidence; returns fading past 80 deg; a
# 10%-reflective surface seen to 12 m; 30% of the beams at depth edges mixed, 0.1% short returns; 0.05 deg
# of mirror jitter; a mirror turning once a scan; 5 ms from the last beam to the stamp.
REALISTIC = LaserEffects(sweep=True, latency_s=0.005, range_noise_per_m=0.0005, incidence_noise=0.2,
                         dropout_incidence_deg=80.0, detection_range_10pct_m=12.0, default_reflectivity=0.5,
                         mixed_pixel_probability=0.3, mixed_pixel_edge_m=0.3, short_return_probability=0.001,
                         angular_jitter_deg=0.05)

PROFILES = {
    "ideal": SensorProfile("ideal", "the robot's own laser description, no effects (the default)", IDEAL),
    "realistic": SensorProfile(
        "realistic", "the robot's own fan and rate with every effect at a typical indoor scanner's size",
        REALISTIC, noise_stddev=0.01),
    # SICK LMS 291 at 1 deg resolution: 181 beams over 180 deg at 75 Hz (the mirror turns once a
    # scan: the fan takes half of it), range 80 m, 30 m at 10% reflectivity, statistical error
    # 1 sigma 1 cm in cm mode (resolution 1 cm). The Intel lab log's class of sensor.
    "sick-lms": SensorProfile(
        "sick-lms", "SICK LMS 291-like: 181 beams over 180 deg, 75 Hz, 80 m (30 m at 10%), 1 cm noise",
        dataclasses.replace(REALISTIC, detection_range_10pct_m=30.0, range_noise_per_m=0.0),
        samples=181, angle_min=-math.pi / 2, angle_max=math.pi / 2, range_min=0.0, range_max=80.0,
        range_resolution=0.01, noise_stddev=0.01, update_rate=75.0),
    # The same unit as the Intel Research Lab's log shows it: `duckiesim calibrate` on the whole log
    # (904 of GMapping's poses; README: Realism) fitted the incidence noise, the detection range,
    # short returns and mixed pixels; its range noise per metre (0.01, at the search's bound: it stands
    # in for the map's and the reference's errors, which grow the real residuals with range) halved.
    # experiments/sim-vs-real.yaml drives the simulated lab with it.
    "sick-lms-intel": SensorProfile(
        "sick-lms-intel", "the SICK LMS 291-like unit as calibrated on the Intel lab's log (5% short returns, "
        "46% mixed pixels, 8.8 m at 10%)",
        dataclasses.replace(REALISTIC, detection_range_10pct_m=8.8, range_noise_per_m=0.005, incidence_noise=0.55,
                            dropout_incidence_deg=90.0, short_return_probability=0.05, mixed_pixel_probability=0.46),
        samples=181, angle_min=-math.pi / 2, angle_max=math.pi / 2, range_min=0.0, range_max=80.0,
        range_resolution=0.01, noise_stddev=0.01, update_rate=75.0),
    # Hokuyo UTM-30LX: 1081 beams over 270 deg (0.25 deg), 40 Hz (25 ms a turn: the fan takes 3/4
    # of it), 0.1-30 m, accuracy +-30 mm to 10 m and +-50 mm to 30 m (1 sigma about half of that),
    # 1 mm resolution, 30 m guaranteed on white paper (about 10 m at 10%).
    "hokuyo-utm30lx": SensorProfile(
        "hokuyo-utm30lx", "Hokuyo UTM-30LX-like: 1081 beams over 270 deg, 40 Hz, 0.1-30 m, 1.5-2.5 cm noise",
        dataclasses.replace(REALISTIC, detection_range_10pct_m=10.0, range_noise_per_m=0.0005),
        samples=1081, angle_min=-3 * math.pi / 4, angle_max=3 * math.pi / 4, range_min=0.1, range_max=30.0,
        range_resolution=0.001, noise_stddev=0.015, update_rate=40.0),
    # A low-cost 360-degree unit (LDS-01 / RPLIDAR A1 class): 360 beams over the full turn at 5 Hz
    # (200 ms a scan: the largest motion distortion), 0.12-3.5 m, accuracy +-15 mm below 0.5 m and
    # +-5% beyond (1 sigma: 1 cm + 2.5% of the range), 1 mm resolution.
    "low-cost-360": SensorProfile(
        "low-cost-360", "LDS-01 / RPLIDAR A1-like: 360 beams over 360 deg, 5 Hz, 0.12-3.5 m, 1 cm + 2.5% noise",
        dataclasses.replace(REALISTIC, detection_range_10pct_m=3.5, range_noise_per_m=0.025, angular_jitter_deg=0.2),
        samples=360, angle_min=0.0, angle_max=2 * math.pi, range_min=0.12, range_max=3.5,
        range_resolution=0.001, noise_stddev=0.01, update_rate=5.0),
}


def profile(name: str) -> SensorProfile:
    if name not in PROFILES:
        raise ConfigError(f"sensor_profile must be one of {', '.join(PROFILES)}, not {name!r}")
    return PROFILES[name]


def resolve_effects(profile_name: str, overrides: dict | None) -> LaserEffects:
    """The profile's effects with a config's ``laser_effects`` keys laid over them."""
    base = profile(profile_name).effects
    if not overrides:
        return base
    from duckiesim.config import from_dict, to_dict

    return from_dict(LaserEffects, {**to_dict(base), **overrides}, "laser_effects")


# -- timing ----------------------------------------------------------------------------------------

def beam_times(samples: int, angle_increment: float, period: float, effects: LaserEffects) -> np.ndarray:
    """Each beam's instant relative to the scan's stamp, as the sensor takes it (s, <= 0): the last
    beam at -latency, the others before it at the mirror's pace."""
    return declared_beam_times(samples, angle_increment, period, effects) - effects.latency_s


def declared_beam_times(samples: int, angle_increment: float, period: float, effects: LaserEffects) -> np.ndarray:
    """Each beam's instant relative to its last beam, as a driver declares it (LaserScan's
    time_increment; the latency is not known to it): zeros for an instant scan."""
    if not effects.sweep or samples < 2:
        return np.zeros(samples)
    increment = time_increment(samples, angle_increment, period, effects)
    return -increment * np.arange(samples - 1, -1, -1, dtype=float)


def time_increment(samples: int, angle_increment: float, period: float, effects: LaserEffects) -> float:
    """Seconds between consecutive beams (0 without the sweep)."""
    if not effects.sweep or samples < 2:
        return 0.0
    if effects.sweep_fraction is not None:
        return effects.sweep_fraction * period / (samples - 1)
    return min(abs(angle_increment) / (2 * math.pi) * period, period / (samples - 1))


# -- what a return becomes -------------------------------------------------------------------------

DRAW_BLOCK = 64  # scans' random numbers drawn at a time (one call per scan costs more than the numbers)


class BeamDraws:
    """Each scan's random numbers, the same count every scan (the same seed gives the same scans
    whichever effects fire): a standard normal per beam for the range noise, a uniform that decides
    whether the return is lost, and one that decides a short return (below its probability p, where
    it also places it: u / p is uniform) or a mixed pixel (above 1 - p)."""

    def __init__(self, rng: np.random.Generator, samples: int, jitter: bool = False):
        self.rng = rng
        self._normal = np.empty((DRAW_BLOCK, samples))
        self._uniform = np.empty((DRAW_BLOCK, 2, samples))
        self._jitter = np.empty((DRAW_BLOCK, samples)) if jitter else None
        self._row = DRAW_BLOCK
        self._jitter_row = DRAW_BLOCK

    def next(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(noise, lose, odd) for one scan."""
        if self._row == DRAW_BLOCK:
            self.rng.standard_normal(out=self._normal)
            self.rng.random(out=self._uniform)
            self._row = 0
        row = self._row
        self._row += 1
        return self._normal[row], self._uniform[row, 0], self._uniform[row, 1]

    def next_jitter(self) -> np.ndarray:
        """Standard normals for one cast's beam directions (a stream of their own blocks: a cast and
        its delivery happen at different steps)."""
        if self._jitter_row == DRAW_BLOCK:
            self.rng.standard_normal(out=self._jitter)
            self._jitter_row = 0
        self._jitter_row += 1
        return self._jitter[self._jitter_row - 1]


@dataclass
class SurfaceTable:
    """Per world geom: reflectivity, dropout probability and transparency (index = geom id; one
    more entry at the end, the default surface, is what geom id -1, no hit, reads)."""

    reflectivity: np.ndarray
    dropout: np.ndarray
    transparent: np.ndarray

    @staticmethod
    def of(geom_names: list[str], effects: LaserEffects) -> "SurfaceTable":
        count = len(geom_names) + 1
        table = SurfaceTable(np.full(count, effects.default_reflectivity), np.zeros(count), np.zeros(count, bool))
        for index, name in enumerate(geom_names):
            material = effects.material_of(name or "")
            if material is not None:
                table.reflectivity[index] = material.reflectivity
                table.dropout[index] = material.dropout
                table.transparent[index] = material.transparent
        return table


def returns(true: np.ndarray, cos_incidence: np.ndarray, geomid: np.ndarray, surfaces: SurfaceTable,
            effects: LaserEffects, noise_stddev: float, noise_mean: float, draws) -> np.ndarray:
    """Ranges (float64, NaN where the return is lost, -1 where nothing was hit) from true hit
    distances (-1: no hit), the cosine of each hit's incidence and the geom hit (-1: none);
    ``draws`` = (noise, lose, odd) as ``BeamDraws.next`` gives them.

    The incidence fade is linear in the cosine, from cos(dropout_incidence_deg) down to 0 at grazing."""
    noise, lose, odd = draws
    hit = true >= 0.0
    cos = np.maximum(cos_incidence, 1e-3)
    sigma = noise_stddev + effects.range_noise_per_m * true
    if effects.incidence_noise:
        sigma *= 1.0 + effects.incidence_noise * (1.0 / cos - 1.0)
    ranges = sigma * noise
    ranges += true + noise_mean
    keep = None  # the probability the return survives every way of being lost
    if effects.dropout_incidence_deg < 90.0:
        keep = np.minimum(cos * (1.0 / math.cos(math.radians(effects.dropout_incidence_deg))), 1.0)
    if effects.detection_range_10pct_m is not None:
        reach = np.sqrt(surfaces.reflectivity[geomid] * cos * (1.0 / REFERENCE_REFLECTIVITY))
        reach *= effects.detection_range_10pct_m
        seen = np.clip(0.5 - (true / reach - 1.0) * (0.5 / DETECTION_SOFTNESS), 0.0, 1.0)
        keep = seen if keep is None else keep * seen
    if effects.materials and surfaces.dropout.any():
        stays = 1.0 - surfaces.dropout[geomid]
        keep = stays if keep is None else keep * stays
    if keep is not None:
        ranges[lose >= keep] = np.nan
    if effects.mixed_pixel_probability and len(true) > 2:
        _mix_edges(ranges, true, hit, effects, odd)
    short_share = effects.short_return_probability
    if short_share:
        short = np.flatnonzero(odd < short_share)
        if len(short):
            reach = np.where(hit[short], true[short], 30.0)
            ranges[short] = np.minimum(reach, 30.0) * (odd[short] / short_share)
            hit[short] = True
    ranges[~hit] = -1.0
    return ranges


def _mix_edges(ranges, true, hit, effects, odd) -> None:
    """A beam at a depth edge (a neighbour's surface farther by ``mixed_pixel_edge_m``; a neighbour
    with no hit is no surface to mix with) returns, with the effect's probability, a range between
    the two surfaces: its footprint straddles both. A return already lost stays lost."""
    far = np.where(hit, true, np.inf)
    with np.errstate(invalid="ignore"):  # inf - inf between two beams without a return: no edge
        step = np.diff(far)  # far[i + 1] - far[i]
    share = effects.mixed_pixel_probability
    for beams, neighbours in ((np.flatnonzero(step > effects.mixed_pixel_edge_m), 1),  # the next beam is behind
                              (np.flatnonzero(-step > effects.mixed_pixel_edge_m) + 1, -1)):  # the previous one
        if not len(beams):
            continue
        beams = beams[(odd[beams] > 1.0 - share) & hit[beams] & ~np.isnan(ranges[beams])]
        behind = far[beams + neighbours]
        fraction = (1.0 - odd[beams]) / share
        finite = np.isfinite(behind)
        beams, behind, fraction = beams[finite], behind[finite], fraction[finite]
        ranges[beams] = far[beams] + fraction * (behind - far[beams])
