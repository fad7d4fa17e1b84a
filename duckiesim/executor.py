"""Where an experiment's runs execute: in this process (``--workers 1``), in worker processes on
every core (the default), or on a Ray cluster (``--ray [ADDRESS]``); and which runs a rerun can skip.

Every run is a ``Task``: a simulated run, a replay of a log, or a map built from a log, with the
folder its files go to. Each executes single-threaded (BLAS and OpenMP pinned to one thread, as
kiss-icp already is), so a run's files are the same bytes wherever it ran. A task whose files are
whole is marked by ``experiment.json`` beside them (``PREFIX.experiment.json`` for a map), written
last, holding the digest of what decides its result (its settings and duckiesim's source, not the
contents of the data files it names); a rerun with the same digest skips it (``--fresh`` redoes
it). Ctrl-C or SIGTERM: runs not started are dropped, the running ones are told to stop at their
next scan (their partial files are whole and marked interrupted, never skipped by a rerun), and
the finished ones are kept.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import itertools
import json
import os
import signal
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from duckiesim import interrupts, outputs

MARKER = "experiment.json"
MAP_MARKER_SUFFIX = ".experiment.json"
SINGLE_THREADED = {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                          "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")}
TASKS_PER_WORKER = 200  # then a fresh process: memory a long sweep's runs leave behind does not pile up
RAY_CONNECT_TIMEOUT_S = 5.0
IN_FLIGHT_PER_WORKER = 2  # tasks handed out ahead: the parent's memory stays flat over any number of runs


@dataclass(frozen=True)
class Task:
    kind: str  # run | replay | map
    folder: Path  # a run's folder; a map's PREFIX
    config: object = None  # RunConfig (run, replay)
    replay: object = None  # replay.ReplayOptions (replay)
    log_map: object = None  # experiments.LogMap (map)
    isolate: bool = False  # a fresh process of its own (its peak memory is its own)
    digest: str = ""
    cost: float = 0.0  # a guess of its work (simulated or logged seconds): the longest start first


@dataclass
class Outcome:
    metrics: dict  # a run's / replay's metrics.json (+ peak_rss_mb when isolated); a map's figures
    interrupted: bool
    seconds: float = 0.0  # the task's own time where it executed
    resumed: bool = False  # found whole on disk, not run


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def digest(*parts) -> str:
    """What decides a task's result: its settings and the code that runs them (a changed
    duckiesim, an edited checkout too, runs it again)."""
    text = json.dumps([code_digest(), *parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


_code = {}


def code_digest() -> str:
    """The version and every source file of the package, hashed once per process."""
    if "digest" not in _code:
        from duckiesim import __version__

        package = Path(__file__).resolve().parent
        hasher = hashlib.sha256(__version__.encode())
        for path in sorted(package.rglob("*.py")):
            hasher.update(str(path.relative_to(package)).encode() + b"\0" + path.read_bytes())
        _code["digest"] = hasher.hexdigest()
    return _code["digest"]


def marker_path(task: Task) -> Path:
    if task.kind == "map":
        return task.folder.with_name(task.folder.name + MAP_MARKER_SUFFIX)
    return task.folder / MARKER


def finished(task: Task) -> Outcome | None:
    """The task's outcome if its files are whole from a run with the same digest, else None."""
    try:
        marker = json.loads(marker_path(task).read_text())
        if marker.get("digest") != task.digest:
            return None
        if task.kind == "map":
            metrics = marker["figures"]
            if not Path(metrics["map"]).exists():
                return None
        else:
            metrics = json.loads((task.folder / "metrics.json").read_text())
            metrics.update(marker.get("extra", {}))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if metrics.get("interrupted"):
        return None
    return Outcome(metrics, False, float(marker.get("seconds", 0.0)), resumed=True)


def _execute(task: Task) -> Outcome:
    """The task, here; its marker written last when it ran to the end."""
    start = time.perf_counter()
    with contextlib.suppress(FileNotFoundError):
        marker_path(task).unlink()  # from here on the folder is not whole until the task ends
    extra: dict = {}
    if task.kind == "map":
        metrics, interrupted = _build_map(task)
    elif task.kind == "replay":
        from duckiesim.replay import replay

        result = replay(task.config, task.replay, task.folder, progress=False, overwrite=True)
        metrics, interrupted = result.metrics, result.interrupted
    else:
        from duckiesim.runner import run

        result = run(task.config, task.folder, progress=False, overwrite=True)  # the experiment's own folders
        metrics, interrupted = result.metrics, result.interrupted
    if task.isolate and task.kind != "map":
        extra["peak_rss_mb"] = peak_rss_mb()
        metrics["peak_rss_mb"] = extra["peak_rss_mb"]
    seconds = time.perf_counter() - start
    if not interrupted:
        record = {"digest": task.digest, "seconds": seconds, "kind": task.kind}
        record.update({"figures": metrics} if task.kind == "map" else {"extra": extra})
        outputs.write_json(marker_path(task), record)
    return Outcome(metrics, interrupted, seconds)


def _build_map(task: Task) -> tuple[dict, bool]:
    from duckiesim.experiments import map_entry
    from duckiesim.logmap import build_log_map

    task.folder.parent.mkdir(parents=True, exist_ok=True)
    figures = build_log_map(task.log_map.options, task.log_map.mapping, task.folder, progress=False)
    return map_entry(task.folder, figures), bool(figures["interrupted"])


def peak_rss_mb() -> float:
    """This process's peak resident memory. Linux keeps getrusage's ru_maxrss across exec (a child
    started from a big parent reports the parent's peak), so VmHWM is read where there is one."""
    return _status_mb("VmHWM")


def rss_mb() -> float:
    return _status_mb("VmRSS")


def _status_mb(field: str) -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return float(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# --- worker processes ---

_stopping = {"event": None}  # in a worker: set by the parent when the experiment stops


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _worker_start(stopping=None) -> None:
    """A worker ignores signals between tasks (it is told to stop by its parent, not killed). It
    was started with them blocked (``_spawning``): one sent while it started is dropped here."""
    if stopping is not None:
        _stopping["event"] = stopping
    for number in STOP_SIGNALS:
        signal.signal(number, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


@contextlib.contextmanager
def _spawning():
    """Ctrl-C and SIGTERM held back while worker processes may start: a child inherits the blocked
    mask through exec, so a signal in its first second (importing numpy, before it can ignore
    signals) cannot kill it with a traceback. Threads started meanwhile (the pool's manager, which
    starts replacement workers) keep the mask; this thread gets a held-back signal on leaving."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _in_worker(task: Task) -> Outcome:
    from duckiesim.errors import caused_by_interrupt

    if _stopping["event"] is not None and _stopping["event"].is_set():
        return Outcome({}, True)  # queued before the stop: not started
    signal.signal(signal.SIGINT, signal.default_int_handler)
    interrupts.install()  # SIGTERM too: a KeyboardInterrupt outside the run loop's safe points
    try:
        return _execute(task)
    except KeyboardInterrupt:
        return Outcome({}, True)
    except Exception as error:
        if caused_by_interrupt(error):
            return Outcome({}, True)
        raise
    finally:
        _worker_start()


@contextlib.contextmanager
def _single_threaded_children():
    """Children started meanwhile (spawned: they import numpy afresh) run one thread each."""
    saved = {name: os.environ.get(name) for name in SINGLE_THREADED}
    os.environ.update(SINGLE_THREADED)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


class Executor:
    """Runs tasks, calling ``done(index, outcome)`` as each ends (in any order). ``run`` returns
    True when it was interrupted."""

    description = ""

    def start(self) -> None:
        """Before the first task: what can fail on the user's input (a cluster that does not answer)."""

    def run(self, tasks: list[Task], done: Callable[[int, Outcome], None]) -> bool:
        raise NotImplementedError


class InProcess(Executor):
    """``--workers 1``: one task after another in this process (isolated ones in a child each)."""

    description = "serial, in this process"

    def run(self, tasks, done):
        for index, task in enumerate(tasks):
            try:
                if task.isolate:
                    outcome = _one_in_a_child(task)
                else:
                    outcome = _execute(task)
            except KeyboardInterrupt:
                return True
            done(index, outcome)
            if outcome.interrupted:
                return True
        return False


def _one_in_a_child(task: Task) -> Outcome:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with _single_threaded_children(), ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_start) as pool:
        with _spawning():
            future = pool.submit(_in_worker, task)
        try:
            return future.result()
        except KeyboardInterrupt:
            _signal_pool(pool, interrupts.last_signal() or signal.SIGINT)
            with interrupts.deferred():
                with contextlib.suppress(Exception):
                    future.result()
            raise


def _signal_pool(pool, number: int) -> None:
    for process in list(getattr(pool, "_processes", {}).values()):
        with contextlib.suppress(OSError, ValueError, AttributeError):
            os.kill(process.pid, number)


class Processes(Executor):
    """``--workers N`` (N > 1): N spawned worker processes, a bounded number of tasks in flight."""

    def __init__(self, workers: int):
        self.workers = workers
        self.description = f"{workers} worker processes"

    def run(self, tasks, done):
        shared = longest_first(tasks, [index for index, task in enumerate(tasks) if not task.isolate])
        isolated = longest_first(tasks, [index for index, task in enumerate(tasks) if task.isolate])
        for indices, per_child in ((shared, TASKS_PER_WORKER), (isolated, 1)):
            if indices and self._run_pool(tasks, indices, per_child, done):
                return True
        return False

    def _run_pool(self, tasks, indices: list[int], per_child: int, done) -> bool:
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        interrupted = False
        pending = iter(indices)
        in_flight: dict = {}
        context = multiprocessing.get_context("spawn")
        stopping = context.Event()
        with _single_threaded_children():
            pool = ProcessPoolExecutor(max_workers=min(self.workers, len(indices)), mp_context=context,
                                       initializer=_worker_start, initargs=(stopping,), max_tasks_per_child=per_child)
            try:
                try:
                    with _spawning():
                        for index in _take(pending, self.workers * IN_FLIGHT_PER_WORKER):
                            in_flight[pool.submit(_in_worker, tasks[index])] = index
                    while in_flight:
                        finished_now, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                        for future in finished_now:
                            index = in_flight.pop(future)
                            outcome = future.result()
                            done(index, outcome)
                            interrupted = interrupted or outcome.interrupted
                        if interrupted:
                            break
                        with _spawning():
                            for index in _take(pending, len(finished_now)):
                                in_flight[pool.submit(_in_worker, tasks[index])] = index
                except KeyboardInterrupt:
                    interrupted = True
                if interrupted:
                    stopping.set()
                    self._drain(pool, in_flight, done)
            finally:
                with interrupts.deferred():
                    pool.shutdown(wait=True, cancel_futures=True)
        return interrupted

    @staticmethod
    def _drain(pool, in_flight: dict, done) -> None:
        """After a stop: drop what has not started, tell the running ones to stop, keep what ends."""
        with interrupts.deferred():  # a second Ctrl-C must not lose the runs finishing now
            for future in in_flight:
                future.cancel()
            _signal_pool(pool, interrupts.last_signal() or signal.SIGINT)
            for future, index in in_flight.items():
                if future.cancelled():
                    continue
                with contextlib.suppress(Exception):
                    done(index, future.result())


def longest_first(tasks: list[Task], indices: list[int]) -> list[int]:
    """The order that ends soonest on several workers, roughly: a long replay started last would
    run alone at the end (longest processing time first; ties keep the scenario's order)."""
    return sorted(indices, key=lambda index: -tasks[index].cost)


def _take(iterator: Iterable[int], count: int) -> list[int]:
    return list(itertools.islice(iterator, count))


class RayCluster(Executor):
    """``--ray [ADDRESS]``: each task a Ray task of one CPU, executed in a scratch folder of the
    node that runs it; its files come back to the driver and are written to ``--out`` here. Maps
    built from logs go along with the replays that use them; other inputs (logs, references,
    shipped maps) must be at the same paths on every node (a shared or identical checkout)."""

    def __init__(self, address: str | None):
        self.address = address
        self.description = f"Ray cluster at {address}" if address else "Ray (local, or RAY_ADDRESS)"

    def start(self):
        from duckiesim.errors import ConfigError

        try:
            import ray
        except ImportError:
            raise ConfigError("--ray: the ray package is not installed (pip install 'duckiesim[ray]')") from None
        if not ray.is_initialized():
            _check_reachable(self.address)
            try:
                ray.init(address=self.address, runtime_env={"env_vars": dict(SINGLE_THREADED)},
                         log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as error:
                raise ConfigError(f"--ray {self.address or ''}: cannot reach a Ray cluster ({error})".replace(
                    "\n", " ")) from None

    def run(self, tasks, done):
        import ray

        self.start()
        remote = ray.remote(num_cpus=1, max_retries=0)(_on_ray_node)
        capacity = max(1, int(ray.cluster_resources().get("CPU", 1)))
        pending = iter(longest_first(tasks, list(range(len(tasks)))))
        in_flight: dict = {}
        interrupted = False
        try:
            for index in _take(pending, capacity * IN_FLIGHT_PER_WORKER):
                in_flight[remote.remote(tasks[index], _attachments(tasks[index]))] = index
            while in_flight:
                ready, _ = ray.wait(list(in_flight), num_returns=1)
                for reference in ready:
                    index = in_flight.pop(reference)
                    outcome, files = ray.get(reference)
                    _write_back(tasks[index], outcome, files)
                    done(index, outcome)
                    interrupted = interrupted or outcome.interrupted
                if interrupted:
                    break
                for index in _take(pending, len(ready)):
                    in_flight[remote.remote(tasks[index], _attachments(tasks[index]))] = index
        except KeyboardInterrupt:
            interrupted = True
        if interrupted:
            with interrupts.deferred():
                for reference in in_flight:
                    with contextlib.suppress(Exception):
                        ray.cancel(reference)
        return interrupted


def _check_reachable(address: str | None) -> None:
    """A head that does not answer is said at once (ray.init would retry for minutes)."""
    import socket

    from duckiesim.errors import ConfigError

    if not address or address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--ray {address}: not HOST:PORT (the head's address, as ray start printed it)")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as error:
        raise ConfigError(f"--ray {address}: cannot reach a Ray cluster ({error.strerror or error})") from None


MAP_SETTING = {"replay": "map", "run": "world"}  # where a task names a map this experiment built


def _built_map(task: Task) -> str | None:
    setting = MAP_SETTING.get(task.kind)
    return getattr(task.config, setting) if setting and task.config is not None else None


def _attachments(task: Task) -> dict[str, bytes]:
    """A replay's map (a run's world) built by this experiment: its files go along (the node may
    not share --out)."""
    if _built_map(task) is None:
        return {}
    yaml_path = Path(_built_map(task))
    if not (yaml_path.parent.name == "maps" and yaml_path.with_name(yaml_path.stem + MAP_MARKER_SUFFIX).exists()):
        return {}
    return {path.name: path.read_bytes() for path in yaml_path.parent.glob(yaml_path.stem + ".*")
            if path.is_file() and not path.name.endswith(MAP_MARKER_SUFFIX)}


def _on_ray_node(task: Task, attachments: dict[str, bytes]) -> tuple[Outcome, dict[str, bytes]]:
    """On a Ray worker: the task in a scratch folder; its outcome and its files (relative paths)."""
    with tempfile.TemporaryDirectory(prefix="duckiesim-ray-") as scratch:
        scratch = Path(scratch)
        local = scratch / "task" / task.folder.name
        driver_map, setting = _built_map(task), MAP_SETTING.get(task.kind)
        if attachments:
            maps = scratch / "maps"
            maps.mkdir()
            for name, payload in attachments.items():
                (maps / name).write_bytes(payload)
            config = dataclasses.replace(task.config, **{setting: str(maps / Path(driver_map).name)})
            task = dataclasses.replace(task, config=config)
        original = task.folder
        outcome = _execute(dataclasses.replace(task, folder=local))
        if attachments and (local / "config.yaml").exists():  # it names the map where the driver has it
            import yaml

            resolved = yaml.safe_load((local / "config.yaml").read_text())
            outputs.write_yaml(local / "config.yaml", {**resolved, setting: driver_map})
        scratch_map = str(task.config.map) if attachments and setting == "map" else None
        if scratch_map is not None and (local / "metrics.json").exists():  # a replay's metrics name its map too
            figures = json.loads((local / "metrics.json").read_text())
            if figures.get("map") == scratch_map:
                outputs.write_json(local / "metrics.json", {**figures, "map": driver_map})
            if outcome.metrics.get("map") == scratch_map:
                outcome.metrics = {**outcome.metrics, "map": driver_map}
        root = local.parent if task.kind == "map" else local
        prefix = local.name if task.kind == "map" else ""
        files = {str(path.relative_to(root)): path.read_bytes() for path in sorted(root.rglob("*"))
                 if path.is_file() and path.name.startswith(prefix)}
        if task.kind == "map":
            outcome.metrics = {**outcome.metrics, "map": str(original) + ".yaml"}
            marker = local.with_name(local.name + MAP_MARKER_SUFFIX)
            if marker.exists():  # the figures name the driver's paths
                record = json.loads(marker.read_text())
                record["figures"] = outcome.metrics
                files[marker.name] = (json.dumps(record, indent=2, sort_keys=True) + "\n").encode()
        return outcome, files


def _write_back(task: Task, outcome: Outcome, files: dict[str, bytes]) -> None:
    """A Ray task's files into --out, each written whole, its marker last."""
    root = task.folder.parent if task.kind == "map" else task.folder
    marker = marker_path(task).name
    with contextlib.suppress(FileNotFoundError):
        marker_path(task).unlink()
    for name in sorted(files, key=lambda name: name == marker):  # the scratch folder had the same names
        outputs.atomic_write_bytes(root / name, files[name])


def make_executor(workers: int | None, ray_address: str | None | bool) -> Executor:
    """--ray wins; else --workers (default: every core this process may use)."""
    if ray_address is not None and ray_address is not False:
        return RayCluster(ray_address if isinstance(ray_address, str) and ray_address else None)
    count = available_cores() if workers is None else workers
    return InProcess() if count <= 1 else Processes(count)
