"""Experiments: scenario files (YAML) that run a set of variants over seeds and summarize them.

A scenario file has the keys ``description`` (one line), ``run`` (RunConfig keys shared by every
run), ``seeds`` (list of ints) and ``variants`` (list of ``{name, run}``; the variant's ``run``
keys override the shared ones). Every run's files go to ``OUT/<scenario>/<variant>/seed<N>/``;
``OUT/<scenario>/summary.md`` and ``summary.json`` hold one row per run and one per variant.
Unknown keys anywhere are errors naming the file and the key.

A replay scenario has ``replay`` instead of ``run`` (and its variants ``{name, replay}``): each
run is a ``duckiesim replay`` of a recorded log. Its keys: those of ``replay.ReplayOptions``
(``source``, ``reference``, ``relations``, ``score_on``, ``first_scans``, ``every``, ...), the run
settings a localizer reads (``localizer``, ``initial_pose``, ``localization``, ``amcl``,
``localizer_options``) and ``map``: a map yaml, or a map built from a log, ``{from_log: SOURCE,
poses: REF | null (the mapping front end), scans: all | even | odd, first_scans, every,
relations, mapping: {MappingConfig keys}}`` (``duckiesim map --log``), built once per scenario
into ``OUT/<scenario>/maps/`` before the first replay and shared by every variant that names the
same. A variant's ``map`` replaces the shared one whole (other mappings merge key by key). Relative
paths name files of the repository checkout (``data/...``; the recorded data do not ship with an
installed package). A replay is deterministic per seed; ``seeds`` defaults to ``[0]``.

A scenario may have both ``run`` and ``replay`` (the simulation set beside the real log): each
variant then sets one of them. A simulated run's ``world`` may be a map built from a log as above
(``{from_log: ..., poses: ...}``: the real place as a world), and its files (``world``, ``map``,
``robot``, ``trajectory``, ``packages``) given as relative paths with a ``/`` name files of the
checkout too. ``compare: {real: PREFIX, simulated: PREFIX, metrics: {REAL_COLUMN: SIM_COLUMN},
tolerance: 0.3}`` sets each variant ``simulated/NAME`` beside ``real/NAME``: the relative difference
of each pair of columns' means, and whether it lies within the tolerance (summary ``comparison``).
"""

from __future__ import annotations

import dataclasses
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from duckiesim import config as configuration
from duckiesim import limits, outputs, resources
from duckiesim.config import RunConfig
from duckiesim.errors import ConfigError, DuckiesimError
from duckiesim.localization import registry
from duckiesim.metrics import RECORDED_PATH_KEYS
from duckiesim.sweep import mean_std_ci95, parse_sweep

SCENARIO_KEYS = {"description", "run", "replay", "seeds", "variants", "columns", "isolate", "sweep", "compare"}
COMPARE_KEYS = ("real", "simulated", "metrics", "tolerance")
VARIANT_KEYS = {"name", "run", "replay"}
SUMMARY_COLUMNS = ("ate_rmse_m", "ate_max_m", "yaw_rmse_deg", "nees_mean", "nees_frac_below_chi2_99",
                   "corrections_applied", "corrections_rejected", "corrections_skipped", "realtime_factor")
KIDNAP_COLUMNS = ("kidnap_error_before_m", "kidnap_error_peak_m", "kidnap_noticed_after_s",
                  "kidnap_recovered_after_s", "final_error_m", "localized_after_s", "tracking_while_wrong_max_s",
                  "relocalizations")
CPU_COLUMNS = ("localizer_cpu_ms_median", "localizer_cpu_ms_p95", "localizer_cpu_ms_per_correction_median",
               "localizer_cpu_ms_per_correction_p95", "localizer_cpu_s_per_sim_s", "particles_mean", "peak_rss_mb")
HEALTH_COLUMNS = ("health_tracking_s", "health_uncertain_s", "health_lost_s", "odometry_drift_fraction",
                  "odometry_drift_m", "odometry_drift_yaw_deg", "collisions", "collision_s",
                  "first_collision_s")
# (+ a run along a recorded path, scored at the recording's instants: metrics.RECORDED_PATH_KEYS)
RUN_COLUMNS = SUMMARY_COLUMNS + KIDNAP_COLUMNS + CPU_COLUMNS + HEALTH_COLUMNS + RECORDED_PATH_KEYS
NEVER_COLUMNS = ("kidnap_noticed_after_s", "kidnap_recovered_after_s", "localized_after_s")
# a replay's metrics (replay.summarize_replay); relations_* flatten its relations_estimate
RELATION_COLUMNS = {"relations_used": "relations_used",
                    "relations_translational_mean_m": "translational_mean_m",
                    "relations_translational_std_m": "translational_std_m",
                    "relations_rotational_mean_deg": "rotational_mean_deg",
                    "relations_rotational_std_deg": "rotational_std_deg"}
REPLAY_SUMMARY_COLUMNS = ("scored_poses", "ate_median_m", "ate_rmse_m", "ate_max_m", "within_10cm_share",
                          "beyond_30cm", "yaw_rmse_deg", "nees_mean", "relocalizations", "health_lost_share",
                          "relations_translational_mean_m", "relations_translational_std_m",
                          "relations_rotational_mean_deg", "relations_rotational_std_deg",
                          "localizer_cpu_ms_median", "localizer_cpu_ms_p95", "wall_seconds")
REPLAY_COLUMNS = tuple(dict.fromkeys((
    *REPLAY_SUMMARY_COLUMNS, "scans", "ate_mean_m", "yaw_max_deg", "nees_frac_below_chi2_99", "health_tracking_share",
    "health_uncertain_share", "tracking_while_wrong_max_s", "tracking_while_beyond_30cm", "localized_after_s",
    "odometry_ate_rmse_m", "odometry_ate_max_m", "corrections_applied", "corrections_rejected",
    "corrections_skipped", "reanchors", "global_searches", "localizer_faults", "relations_used",
    "localizer_cpu_ms_per_correction_median", "localizer_cpu_ms_per_correction_p95", "localizer_cpu_s_per_sim_s",
    "particles_mean", "peak_rss_mb", "realtime_factor", "beyond_10cm", "beyond_10cm_checked_by_relations",
    "beyond_10cm_relations_agree_with_estimate", "map_at_reference_median_m", "map_at_reference_within_10cm_share",
    "map_at_reference_beyond_10cm", "map_at_reference_failed", "beyond_10cm_where_map_at_reference_is_too")))
REPLAY_RUN_KEYS = ("localizer", "initial_pose", "localization", "amcl", "localizer_options")  # RunConfig's
LOG_MAP_KEYS = ("from_log", "poses", "scans", "first_scans", "every", "relations", "mapping")
MAPS_FOLDER = "maps"  # OUT/<scenario>/maps/: the maps a replay scenario builds from logs


@dataclass(frozen=True)
class Run:
    variant: str
    seed: int
    config: RunConfig
    replay: object | None = None  # a replay's replay.ReplayOptions (its config: the localizer's settings)
    log_map: str | None = None  # a replay in a map the scenario builds: its name (Scenario.log_maps)
    log_world: str | None = None  # a simulated run in a world of a map the scenario builds: its name
    base_variant: str | None = None  # in a sweep: the variant of the file (``variant`` adds the cell)
    cell: object = None  # in a sweep: its sweep.Cell


@dataclass(frozen=True)
class LogMap:
    """A map a replay scenario builds from a log (``duckiesim map --log``), into OUT/<scenario>/maps/<name>."""

    name: str
    options: object  # logmap.LogMapOptions
    mapping: object  # mapping.MappingConfig


@dataclass(frozen=True)
class Scenario:
    name: str
    path: Path
    description: str
    runs: tuple[Run, ...]
    columns: tuple[str, ...] = SUMMARY_COLUMNS
    isolate: bool = False  # each run in a fresh process: its peak memory is its own (peak_rss_mb)
    kind: str = "run"  # run | replay | mixed (both: each variant one)
    log_maps: tuple[LogMap, ...] = ()
    files: tuple[tuple[str, str, str], ...] = ()  # a replay scenario's inputs: (where, as written, resolved)
    sweep: object = None  # sweep.Sweep, or None
    compare: dict | None = None  # {real, simulated, metrics, tolerance} (module docstring)


# A variant's name is its folder below the scenario's (``/`` groups, as ``default/ekf-icp``):
# parts of letters, digits and _ . + = , - that do not start with a dot (so no ``..``), no empty part.
SAFE_NAME = re.compile(r"[A-Za-z0-9_+=,-][A-Za-z0-9_.+=,-]{0,63}")
MAX_VARIANT_PARTS = 4


def check_variant_name(name, where: str) -> None:
    if not isinstance(name, str):
        raise ConfigError(f"{where}: name must be text, not {configuration.show(name)}")
    parts = name.split("/")
    if len(parts) > MAX_VARIANT_PARTS or not all(SAFE_NAME.fullmatch(part) for part in parts):
        raise ConfigError(f"{where}: name {configuration.show(name)} is not a safe folder name: up to "
                          f"{MAX_VARIANT_PARTS} parts joined by '/', each of letters, digits and _ . + = , - "
                          f"(at most 64), not starting with a dot")


def check_scenario(scenario: "Scenario", out: Path | None = None) -> None:
    """Build every run of the scenario as it would start (robot, world, start, route, map,
    localizer; see runner.prepare), so that a fault in its last variant stops it before its
    first run; and check its output folder. Runs that differ only by seed are built once (where
    the seed picks the start, each start is checked, without building the localizer again)."""
    from duckiesim import paths
    from duckiesim.runner import prepare

    if out is not None:
        folder = paths.check_out_dir(out / scenario.name, "--out")
        for run in scenario.runs:  # no file where a run's folder (or a folder above it) would go
            target = folder / run.variant / f"seed{run.seed}"
            for above in (target, *target.parents):
                if above == folder:
                    break
                if above.exists() and not above.is_dir():
                    raise ConfigError(f"--out {target}: {'' if above == target else str(above) + ' '}exists and "
                                      f"is not a folder")
        for log_map in scenario.log_maps:  # the maps from logs: OUT/<scenario>/maps/<name>.*
            paths.check_prefix(folder / MAPS_FOLDER / log_map.name,
                               (".pgm", ".yaml", ".tum", ".json", ".config.yaml"), "--out")
    for where, written, resolved in scenario.files:
        if not Path(resolved).exists():
            raise _data_file_missing(f"{scenario.path}: {where}", written, resolved)
    if scenario.kind != "run":
        _check_replays(scenario)
    checked = set()
    for run in scenario.runs:
        if run.replay is not None:
            continue
        if run.log_world is not None:  # its world is built later: what can be read now is
            _check_in_a_log_world(scenario, run)
            continue
        key = repr(configuration.to_dict(dataclasses.replace(run.config, seed=0)))
        if key in checked and not run.config.random_start:
            continue
        # the seed picks a random start: each seed's start is checked, the localizer once
        config = run.config if key not in checked else dataclasses.replace(run.config, localizer="none")
        try:
            prepare(config)
        except DuckiesimError as error:
            raise type(error)(f"{scenario.path}: variant {run.variant!r}, seed {run.seed}: {error}") from None
        checked.add(key)


def _check_replays(scenario: "Scenario") -> None:
    """A replay scenario's inputs, as its replays and maps will read them: every file there, each
    log read and each reference matched to it once (covering some of the scans used), the relations
    and the maps given read, every localizer and its settings known. Maps from logs are built later."""
    from duckiesim.logs import open_log
    from duckiesim.map_source import load_localization_map
    from duckiesim.reference import load_reference, match_reference
    from duckiesim.relations import load_relations
    from duckiesim.runner import localizer_settings

    logs, references, matches, others = {}, {}, {}, {}

    def log_of(source: str, log_options: dict):
        key = (source, repr(sorted(log_options.items())))
        if key not in logs:
            logs[key] = open_log(source, **log_options)
        return logs[key]

    def covers(source, log_options, reference: str, tolerance: float, first_scans, every, what: str) -> None:
        log = log_of(source, log_options)
        if reference not in references:
            references[reference] = load_reference(reference)
        key = (source, repr(sorted(log_options.items())), reference, tolerance)
        if key not in matches:
            matches[key] = match_reference(references[reference], log, tolerance)
        match = matches[key]
        stop = len(log) if first_scans is None else min(first_scans, len(log))
        if not (match.index[np.arange(0, stop, every)] >= 0).any():
            raise ConfigError(f"{what} {reference}: covers none of the scans of {source} used ({match.method}: "
                              f"{match.detail})")

    def once(kind: str, name: str, load) -> None:
        if (kind, name) not in others:
            others[(kind, name)] = load(name)

    def inputs(options, reference, what: str) -> None:
        """The log reads, the reference (or the poses) covers its scans, the relations load."""
        log_of(options.source, options.log_options)
        if reference is not None:
            covers(options.source, options.log_options, reference, options.reference_tolerance_s,
                   options.first_scans, options.every, what)
        if options.relations is not None:
            once("relations", options.relations, load_relations)

    for log_map in scenario.log_maps:
        options = log_map.options
        try:
            inputs(options, options.poses, "poses")
        except DuckiesimError as error:
            raise type(error)(f"{scenario.path}: map {log_map.name} (from_log {options.source}): {error}") from None
    for run in scenario.runs:
        if run.replay is None:
            continue
        options, config = run.replay, run.config
        try:
            inputs(options, options.reference, "reference")
            if run.log_map is None:
                once("map", config.map, lambda name: load_localization_map(name, None))
            localizer_settings(config, registry.factory(config.localizer))
        except DuckiesimError as error:
            raise type(error)(f"{scenario.path}: variant {run.variant!r}, seed {run.seed}: {error}") from None


def _check_in_a_log_world(scenario: "Scenario", run: Run) -> None:
    """A simulated run in a world the scenario builds from a log: its robot, its recorded path and
    its localizer's settings (the world itself is checked as it is built)."""
    from duckiesim.runner import localizer_settings, robot_for
    from duckiesim.trajectories import recorded_path

    config = run.config
    try:
        robot_for(config)
        recorded_path(config.trajectory)  # (None for anything but a recorded path's file)
        localizer_settings(config, registry.factory(config.localizer))
    except DuckiesimError as error:
        raise type(error)(f"{scenario.path}: variant {run.variant!r}, seed {run.seed}: {error}") from None


def known_scenarios() -> dict[str, Path]:
    return {path.stem: path for path in sorted(resources.experiments_dir().glob("*.yaml"))}


def load_scenario(name_or_path: str) -> Scenario:
    path = Path(name_or_path)
    if not path.suffix:
        known = known_scenarios()
        if name_or_path not in known:
            raise ConfigError(f"unknown scenario '{name_or_path}' (known: {', '.join(known)})")
        path = known[name_or_path]
    data = configuration.load_yaml(path)
    for key in data:
        if key not in SCENARIO_KEYS:
            raise ConfigError(f"{path}: unknown key {configuration.show(key)} "
                              f"(known: {', '.join(sorted(SCENARIO_KEYS))})")
    if not SAFE_NAME.fullmatch(path.stem):
        raise ConfigError(f"{path}: a scenario's file name must be a safe folder name (letters, digits, "
                          f"_ . + = , -; not starting with a dot)")
    if not isinstance(data.get("description", ""), str):
        raise ConfigError(f"{path}: 'description' must be one line of text")
    kind = "mixed" if "run" in data and "replay" in data else "replay" if "replay" in data else "run"
    bases = {}
    for section in ("run", "replay"):
        if section not in data and kind != section:
            continue
        bases[section] = data.get(section) or {}
        if not isinstance(bases[section], dict):
            raise ConfigError(f"{path}: '{section}' must be a mapping of {section} settings")
        if "seed" in bases[section]:
            raise ConfigError(f"{path}: {section}: seed is set by 'seeds', not in '{section}'")
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool)
                                                           for s in seeds):
        raise ConfigError(f"{path}: 'seeds' must be a non-empty list of integers")
    repeated = sorted({seed for seed in seeds if seeds.count(seed) > 1}) if len(set(seeds)) != len(seeds) else []
    if repeated:
        raise ConfigError(f"{path}: seeds: {configuration.show(repeated[0])} is given more than once (each seed's "
                          f"run has one folder)")
    has_variants = bool(data.get("variants"))
    if kind == "mixed" and not has_variants:
        raise ConfigError(f"{path}: a scenario with both 'run' and 'replay' lists variants, each setting one of them")
    variants = data.get("variants") or [{"name": "default", kind: {}}]
    if not isinstance(variants, list):
        raise ConfigError(f"{path}: 'variants' must be a list")
    if kind == "mixed":
        for section in ("run", "replay"):
            if not any(isinstance(variant, dict) and section in variant for variant in variants):
                raise ConfigError(f"{path}: '{section}' is given but no variant sets '{section}' (each variant "
                                  f"sets one of them)")
    swept = parse_sweep(data["sweep"], str(path)) if "sweep" in data else None
    cells = swept.cells if swept is not None else (None,)
    if len(variants) * len(seeds) * len(cells) > limits.MAX_SCENARIO_RUNS:
        raise ConfigError(f"{path}: {len(variants)} variants x {len(seeds)} seeds"
                          f"{f' x {len(cells)} sweep cells' if swept else ''} is more than the "
                          f"{limits.MAX_SCENARIO_RUNS:,} runs a scenario may have")
    runs = []
    replays = _ReplayBuilder(path)  # (also the maps from logs that simulated runs' worlds are)
    for index, variant in enumerate(variants):
        where = f"{path}: variants[{index}]"
        if not isinstance(variant, dict) or "name" not in variant:
            raise ConfigError(f"{where}: a variant is a mapping with a 'name'")
        for key in variant:
            if key not in VARIANT_KEYS:
                raise ConfigError(f"{where}: unknown key {configuration.show(key)} (known: name, run, replay)")
        check_variant_name(variant["name"], where)
        if kind == "mixed":
            if ("run" in variant) == ("replay" in variant):
                raise ConfigError(f"{where} ({variant['name']}): in a scenario with both 'run' and 'replay', a "
                                  f"variant sets one of them")
            section = "run" if "run" in variant else "replay"
        else:
            section = kind
            other = "run" if kind == "replay" else "replay"
            if other in variant:
                raise ConfigError(f"{where} ({variant['name']}): a {kind} scenario's variant sets '{kind}', not "
                                  f"'{other}'")
        override = variant.get(section) or {}
        if not isinstance(override, dict):
            raise ConfigError(f"{where} ({variant['name']}): '{section}' must be a mapping of {section} settings")
        if "seed" in override:
            raise ConfigError(f"{where} ({variant['name']}): {section}: seed is set by 'seeds', not in a variant")
        base = bases[section]
        replaced = ("map", "world")  # a map from a log is replaced whole, not merged key by key
        merged = configuration.merged({k: v for k, v in base.items() if k not in replaced or k not in override},
                                      override)
        for cell in cells:
            name = str(variant["name"])
            settings, what = merged, f"{where} ({name})"
            if cell is not None:
                name = f"{name}/{cell.name}" if has_variants else cell.name
                check_variant_name(name, f"{where} ({variant['name']}), sweep cell {cell.name}")
                settings, what = configuration.merged(merged, cell.override()), f"{where} ({variant['name']}), sweep cell {cell.name}"
            for seed in seeds:
                if section == "replay":
                    run = replays.run(name, seed, settings, what)
                else:
                    run = replays.simulated(name, seed, settings, what)
                if cell is not None:
                    run = dataclasses.replace(run, base_variant=str(variant["name"]), cell=cell)
                runs.append(run)
    default_columns = {"replay": REPLAY_SUMMARY_COLUMNS, "run": SUMMARY_COLUMNS,
                       "mixed": REPLAY_SUMMARY_COLUMNS + RECORDED_PATH_KEYS}[kind]
    columns = data.get("columns", list(default_columns))
    known_columns = {"replay": REPLAY_COLUMNS, "run": RUN_COLUMNS,
                     "mixed": tuple(dict.fromkeys(REPLAY_COLUMNS + RUN_COLUMNS))}[kind]
    if not isinstance(columns, list):
        raise ConfigError(f"{path}: 'columns' must be a list of metric names")
    for column in columns:
        if column not in known_columns:
            raise ConfigError(f"{path}: columns: unknown {configuration.show(column)} (known"
                              f"{' for a replay' if kind == 'replay' else ''}: {', '.join(known_columns)})")
    names = [str(v["name"]) for v in variants]
    compare = _compare_spec(data["compare"], columns, names, path) if "compare" in data else None
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: variant names must be unique")
    folders = {tuple(run.variant.split("/")) + (f"seed{run.seed}",) for run in runs}
    for folder in folders:
        for cut in range(1, len(folder)):
            if folder[:cut] in folders:
                raise ConfigError(f"{path}: variant folder {'/'.join(folder[:cut])} would hold another run's "
                                  f"folder {'/'.join(folder)}: rename a variant")
    if replays.maps:
        for name in names:
            if name.split("/")[0] == MAPS_FOLDER:
                raise ConfigError(f"{path}: variant {name!r}: the folder {MAPS_FOLDER}/ holds the maps built from "
                                  f"logs: rename the variant")
    isolate = data.get("isolate", False)
    if not isinstance(isolate, bool):
        raise ConfigError(f"{path}: 'isolate' must be true or false")
    if swept is not None:
        for metric in swept.plot:
            if metric not in columns:
                raise ConfigError(f"{path}: sweep: plot: {configuration.show(metric)} is not one of the scenario's "
                                  f"columns ({', '.join(columns)})")
    return Scenario(path.stem, path, str(data.get("description", "")), tuple(runs), tuple(columns), isolate, kind,
                    tuple(replays.maps.values()), tuple(replays.files), swept, compare)


def _compare_spec(spec, columns: list, names: list[str], path: Path) -> dict:
    """``compare`` checked: two variant prefixes, pairs of columns, a relative tolerance."""
    where = f"{path}: compare"
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: a mapping of {', '.join(COMPARE_KEYS)}")
    for key in spec:
        if key not in COMPARE_KEYS:
            raise ConfigError(f"{where}: unknown key {configuration.show(key)} (known: {', '.join(COMPARE_KEYS)})")
    real, simulated = spec.get("real"), spec.get("simulated")
    for label, prefix in (("real", real), ("simulated", simulated)):
        if not isinstance(prefix, str) or not SAFE_NAME.fullmatch(prefix):
            raise ConfigError(f"{where}: {label} must be a variant name's first part, not {configuration.show(prefix)}")
    if real == simulated:
        raise ConfigError(f"{where}: real and simulated must be different prefixes")
    metrics = spec.get("metrics")
    if not isinstance(metrics, dict) or not metrics:
        raise ConfigError(f"{where}: metrics must map a real run's column to a simulated run's")
    for real_column, simulated_column in metrics.items():
        for column in (real_column, simulated_column):
            if column not in columns:
                raise ConfigError(f"{where}: metrics: {configuration.show(column)} is not one of the scenario's "
                                  f"columns")
    tolerance = spec.get("tolerance", 0.3)
    configuration.check_number(f"{where}: tolerance", tolerance, 0.0, 100.0)
    pairs = [name.split("/", 1)[1] for name in names if name.startswith(f"{simulated}/")
             and f"{real}/{name.split('/', 1)[1]}" in names]
    if not pairs:
        raise ConfigError(f"{where}: no variant {simulated}/NAME has a {real}/NAME to be set beside")
    return {"real": real, "simulated": simulated, "metrics": dict(metrics), "tolerance": float(tolerance),
            "pairs": pairs}


def resolve_data_path(value: str) -> Path:
    """A scenario's file: absolute as given; relative, in the repository checkout the package runs
    from (``data/intel/intel.log.xz``), else (an installed package) from the working folder."""
    path = Path(value).expanduser()
    if path.is_absolute():
        return path
    root = resources.checkout_dir()
    return (root / path) if root is not None else path


def _data_file_missing(where: str, written: str, resolved: str) -> ConfigError:
    if not Path(written).expanduser().is_absolute() and resources.checkout_dir() is None:
        return ConfigError(f"{where}: {written} not found: relative paths name files of a duckiesim checkout "
                           f"(data/ ships with the repository, not with the installed package); run from a "
                           f"checkout or give an absolute path")
    return ConfigError(f"{where}: {written} not found (looked for {resolved})")


RUN_FILE_KEYS = ("world", "map", "robot", "trajectory")  # a simulated run's settings that may name files


class _ReplayBuilder:
    """Builds a scenario's replays and its simulated runs: their files resolved, the maps from logs
    they use named once each."""

    def __init__(self, path: Path):
        from duckiesim import replay

        self.path = path
        self.option_keys = tuple(f.name for f in dataclasses.fields(replay.ReplayOptions))
        self.maps: dict[str, LogMap] = {}  # by the options' repr: one build per distinct map
        self.files: list[tuple[str, str, str]] = []

    def _file(self, value, where: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise ConfigError(f"{where} must be a file's path, not {configuration.show(value)}")
        resolved = str(resolve_data_path(value))
        if (where, value, resolved) not in self.files:
            self.files.append((where, value, resolved))
        return resolved

    def run(self, variant: str, seed: int, merged: dict, where: str) -> Run:
        from duckiesim.replay import ReplayOptions

        known = (*self.option_keys, *REPLAY_RUN_KEYS, "map")
        for key in merged:
            if key not in known:
                raise ConfigError(f"{where}: replay: unknown key {configuration.show(key)} (known: "
                                  f"{', '.join(sorted(known))})")
        options = {key: merged[key] for key in self.option_keys if key in merged}
        for key in ("source", "reference", "relations"):
            if options.get(key) is not None:
                options[key] = self._file(options[key], f"replay: {key}")
        if options.get("source") is None:
            raise ConfigError(f"{where}: replay: 'source' names the log to replay")
        replay_options = configuration.from_dict(ReplayOptions, options, f"{where}: replay")
        settings = {key: merged[key] for key in REPLAY_RUN_KEYS if key in merged}
        chosen = merged.get("map")
        log_map = None
        if isinstance(chosen, dict):
            log_map = self._log_map(chosen, replay_options.log_options, f"{where}: replay: map", "replay: map")
            settings["map"] = None
        elif chosen is None:
            raise ConfigError(f"{where}: replay: 'map' is a map yaml or {{from_log: SOURCE, poses: REF | null, "
                              f"scans: all | even | odd}}")
        else:
            settings["map"] = self._file(chosen, "replay: map")
        config = configuration.from_dict(RunConfig, {**settings, "seed": seed}, f"{where}: replay")
        if config.localizer == registry.NONE:
            raise ConfigError(f"{where}: replay: localizer none has nothing to replay; name a localizer")
        return Run(variant, seed, config, replay_options, log_map)

    def simulated(self, variant: str, seed: int, merged: dict, where: str) -> Run:
        """A simulated run: its files in the checkout (a value with a ``/``), its world perhaps a map
        built from a log (replaced by that map's yaml when it is built: ``_run_task``)."""
        settings, log_world = dict(merged), None
        for key in RUN_FILE_KEYS:
            value = settings.get(key)
            if isinstance(value, str) and "/" in value:
                settings[key] = self._file(value, f"run: {key}")
        if isinstance(settings.get("packages"), dict):
            settings["packages"] = {name: self._file(folder, f"run: packages: {name}") if isinstance(folder, str)
                                    else folder for name, folder in settings["packages"].items()}
        if isinstance(settings.get("world"), dict):
            log_world = self._log_map(settings["world"], {}, f"{where}: run: world", "run: world")
            settings["world"] = "default"  # a stand-in until the map is built
        config = configuration.from_dict(RunConfig, {**settings, "seed": seed}, where)
        return Run(variant, seed, config, log_world=log_world)

    def _log_map(self, spec: dict, log_options: dict, where: str, label: str) -> str:
        from duckiesim.logmap import LogMapOptions, log_mapping_defaults

        for key in spec:
            if key not in LOG_MAP_KEYS:
                raise ConfigError(f"{where}: unknown key {configuration.show(key)} (known: {', '.join(LOG_MAP_KEYS)})")
        if "from_log" not in spec:
            raise ConfigError(f"{where}: 'from_log' names the log the map is built from")
        values = {"source": self._file(spec["from_log"], f"{label}: from_log"),
                  "poses": None if spec.get("poses") is None else self._file(spec["poses"], f"{label}: poses"),
                  "relations": None if spec.get("relations") is None else self._file(spec["relations"],
                                                                                     f"{label}: relations"),
                  "scans": spec.get("scans", "all"), "log_options": log_options,
                  **{key: spec[key] for key in ("first_scans", "every") if key in spec}}
        if values["scans"] not in ("all", "even", "odd"):
            raise ConfigError(f"{where}: scans must be all, even or odd, not {configuration.show(values['scans'])}")
        options = configuration.from_dict(LogMapOptions, values, where)
        defaults = log_mapping_defaults()
        mapping = spec.get("mapping") or {}
        if not isinstance(mapping, dict):
            raise ConfigError(f"{where}: mapping must be a mapping of map settings")
        mapping = configuration.from_dict(type(defaults), configuration.merged(configuration.to_dict(defaults), mapping),
                                          f"{where}: mapping")
        key = repr((configuration.to_dict(options), configuration.to_dict(mapping)))
        if key not in self.maps:
            self.maps[key] = LogMap(self._map_name(options), options, mapping)
        return self.maps[key].name

    def _map_name(self, options) -> str:
        def stem(value: str) -> str:
            name = Path(value).name
            for suffix in (".xz", ".gz", ".bz2", ".log", ".bag", ".tum", ".txt"):
                name = name.removesuffix(suffix)
            return name

        name = stem(options.source)
        if options.poses is None:
            name += "-front-end"
        elif options.poses != options.source:
            name += f"-at-{stem(options.poses)}"
        name += "" if options.scans == "all" else f"-{options.scans}"
        name += f"-first{options.first_scans}" if options.first_scans is not None else ""
        name += f"-every{options.every}" if options.every != 1 else ""
        name = re.sub(r"[^A-Za-z0-9_.+=,-]", "_", name).lstrip(".")[:56] or "map"
        taken = {log_map.name for log_map in self.maps.values()}
        unique, number = name, 2
        while unique in taken:
            unique, number = f"{name}-{number}", number + 1
        return unique


def _format(value) -> str:
    if value is None:
        return "never"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _cell(value) -> str:
    return "-" if value is None else _format(value)


def summarize(scenario: Scenario, rows: list[dict]) -> dict:
    columns = [c for c in scenario.columns if any(c in row for row in rows)]
    per_variant = []
    for variant in dict.fromkeys(row["variant"] for row in rows):
        chosen = [row for row in rows if row["variant"] == variant]
        entry = {"variant": variant, "runs": len(chosen)}
        if "cell" in chosen[0]:
            entry.update({key: chosen[0][key] for key in ("base_variant", "cell", "sweep")})
        for column in columns:
            values = [row.get(column) for row in chosen]
            numbers = [v for v in values if isinstance(v, (int, float))]
            statistics = mean_std_ci95(numbers)
            entry[f"{column}_mean"] = float(np.mean(numbers)) if numbers else None
            entry[f"{column}_max"] = float(np.max(numbers)) if numbers else None
            entry[f"{column}_std"] = statistics["std"]  # sample standard deviation over seeds
            entry[f"{column}_ci95"] = statistics["ci95"]  # half-width of the mean's 95% interval (Student t)
            if column in NEVER_COLUMNS:
                entry[f"{column}_runs"] = len(numbers)
        per_variant.append(entry)
    summary = {"scenario": scenario.name, "description": scenario.description, "columns": columns,
               "runs": rows, "variants": per_variant}
    if scenario.compare is not None:
        summary["comparison"] = compare_variants(scenario.compare, per_variant)
    if scenario.sweep is not None:
        summary["sweep"] = {"mode": scenario.sweep.mode, "keys": list(scenario.sweep.keys),
                            "plot": list(scenario.sweep.plot) or columns[:2], "cells": len(scenario.sweep.cells)}
    return summary


def compare_variants(spec: dict, per_variant: list[dict]) -> list[dict]:
    """Each simulated variant's column means beside its real one's: the relative difference
    (simulated - real) / real and whether it lies within the tolerance (None where either is missing)."""
    means = {entry["variant"]: entry for entry in per_variant}
    rows = []
    for name in spec["pairs"]:
        real, simulated = means.get(f"{spec['real']}/{name}"), means.get(f"{spec['simulated']}/{name}")
        for real_column, simulated_column in spec["metrics"].items():
            real_value = real.get(f"{real_column}_mean") if real else None
            simulated_value = simulated.get(f"{simulated_column}_mean") if simulated else None
            difference = None
            if real_value is not None and simulated_value is not None and real_value != 0:
                difference = (simulated_value - real_value) / abs(real_value)
            rows.append({"name": name, "real_column": real_column, "simulated_column": simulated_column,
                         "real": real_value, "simulated": simulated_value, "relative_difference": difference,
                         "within_tolerance": None if difference is None else bool(abs(difference) <= spec["tolerance"]),
                         "tolerance": spec["tolerance"]})
    return rows


def summary_markdown(summary: dict) -> str:
    columns = summary["columns"]
    lines = [f"# {summary['scenario']}", "", summary["description"], "",
             "| variant | seed | " + " | ".join(columns) + " |", "|---|---|" + "---|" * len(columns)]
    for row in summary["runs"]:  # a metric the run's localizer does not have (amcl's relocalizations): -
        lines.append(f"| {row['variant']} | {row['seed']} | " + " | ".join(_format(row[c]) if c in row else "-"
                                                                          for c in columns) + " |")
    lines += ["", "Per variant (mean / max over seeds):", "",
              "| variant | runs | " + " | ".join(columns) + " |", "|---|---|" + "---|" * len(columns)]
    for entry in summary["variants"]:
        has = {c for row in summary["runs"] if row["variant"] == entry["variant"] for c in columns if c in row}
        cells = [f"{_format(entry[f'{c}_mean'])} / {_format(entry[f'{c}_max'])}" if c in has else "-" for c in columns]
        for column in NEVER_COLUMNS:
            if f"{column}_runs" in entry and column in has:
                cells[columns.index(column)] += f" ({entry[f'{column}_runs']}/{entry['runs']} runs)"
        lines.append(f"| {entry['variant']} | {entry['runs']} | " + " | ".join(cells) + " |")
    if summary.get("sweep"):
        keys = summary["sweep"]["keys"]
        lines += ["", f"Per sweep cell ({summary['sweep']['mode']}; mean +- 95% confidence interval over seeds, "
                      f"Student t):", "", "| variant | " + " | ".join(keys) + " | runs | " + " | ".join(columns) + " |",
                  "|---|" + "---|" * (len(keys) + 1 + len(columns))]
        for entry in summary["variants"]:
            values = [_format(entry.get("sweep", {}).get(key)) for key in keys]
            cells = [_format(entry[f"{c}_mean"]) + ("" if entry[f"{c}_ci95"] is None else
                                                    f" +- {_format(entry[f'{c}_ci95'])}") for c in columns]
            lines.append(f"| {entry.get('base_variant', entry['variant'])} | " + " | ".join(values) +
                         f" | {entry['runs']} | " + " | ".join(cells) + " |")
    if summary.get("comparison"):
        lines += ["", "Simulated against real (the variants' means; relative difference (simulated - real) / real):",
                  "", "| variant | real | simulated | real value | simulated value | difference | within tolerance |",
                  "|---|---|---|---|---|---|---|"]
        for entry in summary["comparison"]:
            difference = "-" if entry["relative_difference"] is None else f"{entry['relative_difference']:+.0%}"
            verdict = "-" if entry["within_tolerance"] is None else \
                f"{'yes' if entry['within_tolerance'] else 'no'} (+-{entry['tolerance']:.0%})"
            lines.append(f"| {entry['name']} | {entry['real_column']} | {entry['simulated_column']} | "
                         f"{_cell(entry['real'])} | {_cell(entry['simulated'])} | {difference} | {verdict} |")
    if summary.get("maps"):
        lines += ["", "Maps built from logs (OUT/<scenario>/maps/; relations: the map's own poses):", "",
                  "| map | from | poses | scans | scans used | surface spread m | relations | relations m "
                  "| relations deg | wall s |", "|---|---|---|---|---|---|---|---|---|---|"]
        for name, entry in summary["maps"].items():
            poses = str(entry["poses"])
            poses = "front end" if poses.startswith("front end") else Path(poses).name
            cells = [name, Path(entry["source"]).name, poses,
                     entry["scans"], *("-" if entry.get(key) is None else _format(entry[key]) for key in (
                         "scans_used", "surface_points_stddev_m", "relations_used", "relations_translational_mean_m",
                         "relations_rotational_mean_deg", "wall_seconds"))]
            lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def _row_metrics(metrics: dict) -> dict:
    """A replay's metrics with its relations_estimate flattened into relations_* columns."""
    relations = metrics.get("relations_estimate") or {}
    return {**metrics, **{column: relations[key] for column, key in RELATION_COLUMNS.items() if key in relations}}


MAP_FIGURES = ("source", "poses", "scans", "scans_used", "occupied_cells", "surface_points_stddev_m",
               "front_end_failed_scans", "wall_seconds", "interrupted")


def map_entry(prefix: Path, figures: dict) -> dict:
    """What a scenario's summary keeps of a map it built from a log."""
    entry = {"map": f"{prefix}.yaml", **{key: figures.get(key) for key in MAP_FIGURES}}
    relations = figures.get("relations")
    if relations:
        entry.update({column: relations[key] for column, key in RELATION_COLUMNS.items() if key in relations})
    return entry


LOG_SCANS_GUESS = 13_631  # a whole log's scans, not counted before its replay (the Intel log's)


def _map_tasks(scenario: Scenario, folder: Path) -> list:
    from duckiesim.executor import Task, digest

    return [Task("map", folder / MAPS_FOLDER / log_map.name, log_map=log_map,
                 digest=digest("map", configuration.to_dict(log_map.options), configuration.to_dict(log_map.mapping)))
            for log_map in scenario.log_maps]


def _run_task(scenario: Scenario, item: Run, folder: Path, maps: dict, map_digests: dict):
    from duckiesim.executor import Task, digest

    config = item.config
    if item.log_map is not None:
        config = dataclasses.replace(config, map=maps[item.log_map]["map"])
    if item.log_world is not None:
        config = dataclasses.replace(config, world=maps[item.log_world]["map"])
    kind = "replay" if item.replay is not None else "run"
    replay = configuration.to_dict(item.replay) if item.replay is not None else None
    if item.replay is not None:  # the log's seconds, roughly: its scans at a typical 10 Hz (the whole Intel log: 1,363 s)
        cost = (item.replay.first_scans or LOG_SCANS_GUESS) / item.replay.every / 10.0
    else:
        cost = config.duration
    return Task(kind, folder / item.variant / f"seed{item.seed}", config, item.replay, isolate=scenario.isolate,
                digest=digest(kind, configuration.to_dict(config), replay, map_digests.get(item.log_map),
                              map_digests.get(item.log_world)), cost=cost)


def run_scenario(scenario: Scenario, out: Path, progress: bool = True, workers: int | None = 1,
                 ray_address=None, fresh: bool = False) -> tuple[dict, bool]:
    """Run every (variant, cell, seed) of one scenario; returns (summary, interrupted)."""
    (summary, interrupted), = run_scenarios([scenario], out, progress, workers, ray_address, fresh)[0]
    return summary, interrupted


def run_scenarios(scenarios: list[Scenario], out: Path, progress: bool = True, workers: int | None = None,
                  ray_address=None, fresh: bool = False) -> tuple[list[tuple[dict, bool]], dict]:
    """Run the scenarios' runs together (on every core by default: see duckiesim.executor), maps
    from logs first; returns ([(summary, interrupted)] per scenario, the execution's figures).
    Runs whose files are whole from an earlier call with the same settings are kept, not rerun
    (``fresh``: rerun them). Finished runs are whole on disk; a summary is written per scenario."""
    from tqdm import tqdm

    from duckiesim.executor import finished, make_executor, rss_mb

    executor = make_executor(workers, ray_address)
    executor.start()
    started, rss_start = time.perf_counter(), rss_mb()
    figures = {"executor": executor.description, "runs": 0, "maps": 0, "resumed": 0, "task_seconds": 0.0}
    interrupted = False

    def execute(tasks, done, bar, counted: str) -> bool:
        """Resumed tasks first (no work), the others through the executor."""
        todo = []
        for index, task in enumerate(tasks):
            outcome = None if fresh else finished(task)
            if outcome is None:
                todo.append(index)
                continue
            figures["resumed"] += 1
            done(index, outcome)
            bar.update()

        def one(position, outcome):
            figures["task_seconds"] += outcome.seconds
            figures[counted] += not outcome.interrupted
            done(todo[position], outcome)
            bar.update(not outcome.interrupted)
            bar.set_postfix_str(f"rss {rss_mb():.0f} MB", refresh=False)

        return executor.run([tasks[index] for index in todo], one) if todo else False

    folders = [out / scenario.name for scenario in scenarios]
    map_tasks = [(number, task) for number, scenario in enumerate(scenarios)
                 for task in _map_tasks(scenario, folders[number])]
    maps: list[dict] = [{} for _ in scenarios]
    map_digests: list[dict] = [{} for _ in scenarios]
    if map_tasks:
        def map_done(index, outcome):
            number, task = map_tasks[index]
            if not outcome.interrupted:
                maps[number][task.log_map.name] = outcome.metrics
                map_digests[number][task.log_map.name] = task.digest

        with tqdm(total=len(map_tasks), unit="map", disable=not progress, desc="maps from logs") as bar:
            interrupted = execute([task for _, task in map_tasks], map_done, bar, "maps")
    runs = [(number, item) for number, scenario in enumerate(scenarios) for item in scenario.runs]
    outcomes: dict[int, object] = {}
    if not interrupted:
        run_tasks = [_run_task(scenarios[number], item, folders[number], maps[number], map_digests[number])
                     for number, item in runs]

        def run_done(index, outcome):
            if not outcome.interrupted:
                outcomes[index] = outcome.metrics

        with tqdm(total=len(run_tasks), unit="run", disable=not progress,
                  desc=scenarios[0].name if len(scenarios) == 1 else "experiments") as bar:
            interrupted = execute(run_tasks, run_done, bar, "runs")
    wall = time.perf_counter() - started
    count = max(1, figures["runs"] + figures["maps"])
    parallel = getattr(executor, "workers", 1)
    figures.update({"interrupted": interrupted, "wall_seconds": wall, "parent_rss_mb_start": rss_start, "parent_rss_mb_end": rss_mb(),
                    "overhead_seconds_per_run": max(0.0, wall * parallel - figures["task_seconds"]) / count
                    if figures["runs"] + figures["maps"] else None, "workers": parallel})
    results = []
    for number, scenario in enumerate(scenarios):
        rows = []
        for index, (owner, item) in enumerate(runs):
            if owner != number or index not in outcomes:
                continue
            metrics = outcomes[index]
            if item.replay is not None:
                metrics = _row_metrics(metrics)
            row = {"variant": item.variant, "seed": item.seed, "folder": str(folders[number] / item.variant /
                                                                               f"seed{item.seed}")}
            if item.cell is not None:
                row.update({"base_variant": item.base_variant, "cell": item.cell.name,
                            "sweep": dict(item.cell.values)})
            if item.replay is not None:
                row["map"] = item.log_map or item.config.map
            if item.log_world is not None:
                row["world"] = item.log_world
            rows.append({**row, **{k: metrics.get(k) for k in scenario.columns if k in metrics}})
        summary = summarize(scenario, rows)
        if scenario.log_maps:
            summary["maps"] = maps[number]
        summary["interrupted"] = interrupted and len(rows) < len(scenario.runs)
        summary["execution"] = figures  # of the whole command (every scenario it ran)
        write_summary(scenario, summary, folders[number])
        results.append((summary, summary["interrupted"]))
    return results, figures


def write_summary(scenario: Scenario, summary: dict, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    outputs.write_json(folder / "summary.json", summary)
    outputs.atomic_write_text(folder / "summary.md", summary_markdown(summary))
    if scenario.sweep is not None and summary["runs"]:
        from duckiesim.report import write_sweep_plot

        write_sweep_plot(folder / "summary.png", summary)
