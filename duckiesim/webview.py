"""Rerun's web viewer served from this machine, for a browser here or elsewhere (no display needed).

``duckiesim view`` serves a recording (``--rrd``'s file), ``run --web`` a live run. Both start the
``rerun`` program that rerun-sdk ships (``--serve-web``) as a child process: it serves the viewer's
page over HTTP on ``port`` and relays the data over gRPC on ``grpc_port`` (default ``port + 1``),
both on ``bind`` only (127.0.0.1 unless told: rerun's Python API would listen on every interface).
duckiesim streams into it as any rerun SDK does: a run its recording as it runs, ``view`` the file
(``rerun --serve-web FILE`` would load it itself, but then keeps most of a core busy for as long as
it serves). The relay keeps everything it was sent (up to its memory limit), so a browser that opens
the page late, or again, sees the whole recording. The browser does the drawing (WebGL/WebGPU; a
software rasterizer will do); this machine needs no display and no GPU.
"""

from __future__ import annotations

import contextlib
import errno
import importlib.util
import ipaddress
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import warnings
from dataclasses import dataclass
from pathlib import Path

from duckiesim.errors import DuckiesimError

DEFAULT_BIND = "127.0.0.1"
DEFAULT_PORT = 9090
RRD_MAGIC = b"RRF"  # rerun's file header: "RRF" + a version byte
STARTUP_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0
MIN_SERVER_MEMORY = 1 << 30  # the data server drops the oldest data beyond its limit: rerun's default, 1 GiB


class WebViewError(DuckiesimError):
    """A recording that cannot be served, an address that cannot be listened on, a server that failed."""


@dataclass(frozen=True)
class WebAddress:
    """Where the viewer's page (``port``) and its data (``grpc_port``) are served."""

    bind: str
    port: int
    grpc_port: int

    @property
    def host(self) -> str:
        """The name a browser opens: the bound address, or this machine's name for all interfaces."""
        address = ipaddress.ip_address(self.bind)
        if address.is_unspecified:
            return socket.gethostname()
        return f"[{address}]" if address.version == 6 else str(address)

    @property
    def data_url(self) -> str:
        """What a rerun SDK or viewer connects to."""
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The page to open in a browser, told where its data is."""
        return f"http://{self.host}:{self.port}/?url={urllib.parse.quote(self.data_url, safe='')}"

    @property
    def local_host(self) -> str:
        """Where this machine reaches the servers (to check that they listen, to stream to them)."""
        address = ipaddress.ip_address(self.bind)
        if address.is_unspecified:
            return "::1" if address.version == 6 else "127.0.0.1"
        return str(address)

    @property
    def sdk_url(self) -> str:
        """What this machine's rerun SDK streams to (``viz.RerunViz(web_url=...)``)."""
        host = self.local_host
        return f"rerun+http://{f'[{host}]' if ':' in host else host}:{self.grpc_port}/proxy"


def find_recording(source: str | Path) -> Path:
    """The recording to serve: ``source`` itself (an .rrd file) or the one .rrd in a run's folder,
    checked to be a rerun recording that holds a recording."""
    path = Path(source)
    if not path.exists():
        raise WebViewError(f"view: {source}: no such file or folder")
    if path.is_dir():
        found = sorted(p for p in path.glob("*.rrd") if p.is_file())
        if not found:
            raise WebViewError(f"view: {source}: the folder holds no rerun recording (*.rrd); make one with "
                               f"`duckiesim run --out {source} --rrd {path / 'run.rrd'}`")
        if len(found) > 1:
            raise WebViewError(f"view: {source}: the folder holds {len(found)} recordings "
                               f"({', '.join(p.name for p in found[:4])}{', ...' if len(found) > 4 else ''}): name one")
        path = found[0]
    check_recording(path, str(source) if path == Path(source) else str(path))
    return path


def check_recording(path: Path, name: str) -> None:
    """A readable rerun recording (.rrd), else a one-line error naming ``name``."""
    if not path.is_file():
        raise WebViewError(f"view: {name}: not a regular file")
    try:
        with open(path, "rb") as stream:
            head = stream.read(len(RRD_MAGIC))
    except OSError as error:
        raise WebViewError(f"view: {name}: cannot read it ({error.strerror})") from None
    if head != RRD_MAGIC:
        raise WebViewError(f"view: {name}: not a rerun recording (a .rrd file written by `duckiesim run --rrd FILE`)")
    from rerun.chunk import RrdReader

    try:
        with warnings.catch_warnings():  # a file without rerun's footer (an old format) is read whole: fine
            warnings.simplefilter("ignore")
            recordings = RrdReader(str(path)).recordings()
    except (RuntimeError, ValueError, OSError) as error:
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        reason = reason.split(": ", 1)[1] if reason.startswith("Failed to read RRD file at") else reason
        raise WebViewError(f"view: {name}: a damaged rerun recording ({reason})") from None
    if not recordings:
        raise WebViewError(f"view: {name}: the file holds no recording (only a layout)")


def parse_web_option(text: str) -> tuple[str | None, int | None]:
    """``run --web``'s value: ``PORT``, ``ADDRESS:PORT`` or ``ADDRESS`` (IPv6: ``[ADDRESS]:PORT``) ->
    (bind, port), None where not given."""
    text = text.strip()
    if text.startswith("["):
        bind, closed, rest = text[1:].partition("]")
        if not closed or (rest and not rest.startswith(":")):
            raise WebViewError(f"run: --web {text}: expected [IPv6 ADDRESS]:PORT")
        port = rest[1:] if rest else None
    elif text.count(":") == 1:
        bind, port = text.split(":")
    elif text.count(":") > 1 or not text.isdigit():
        bind, port = text, None  # an address alone (a bare IPv6 one has several colons)
    else:
        bind, port = None, text
    if port is not None and not (port.isdigit() and int(port) <= 65535):
        _bad_port(f"run: --web {text}", port)
    return bind or None, None if port is None else int(port)


def port_number(text: str) -> int:
    """An argparse type: a port, 0 for a free one."""
    if not (text.isdigit() and int(text) <= 65535):
        import argparse

        raise argparse.ArgumentTypeError(f"expected a port from 1 to 65535 (0: a free one), got {text!r}")
    return int(text)


def _bad_port(option: str, value) -> int:
    raise WebViewError(f"{option}: the port must be a number from 1 to 65535 (0: a free one), got {value!r}")


def web_address(bind: str | None, port: int | None, grpc_port: int | None, command: str,
                names: tuple[str, str, str] = ("--bind", "--port", "--grpc-port")) -> WebAddress:
    """The address to serve on, checked: a valid IP address of this machine, ports in range and free
    (0: a free one). ``names``: the options that gave them, for the messages."""
    bind = DEFAULT_BIND if bind is None else bind.strip()
    if bind == "localhost":
        bind = DEFAULT_BIND
    try:
        ipaddress.ip_address(bind)
    except ValueError:
        raise WebViewError(f"{command}: {names[0]} {bind}: not an IP address (127.0.0.1: this machine only; "
                           "0.0.0.0: every interface)") from None
    port = DEFAULT_PORT if port is None else port
    for name, value in ((names[1], port), (names[2], grpc_port)):
        if value is not None and not 0 <= value <= 65535:
            _bad_port(f"{command}: {name}", value)
    data_name = names[2]
    if grpc_port is None:
        data_name = f"{names[1]} (its data port, PORT + 1{'' if names[2] == names[1] else '; or ' + names[2]})"
        grpc_port = 0 if port == 0 else port + 1
        if grpc_port > 65535:
            raise WebViewError(f"{command}: {names[1]} {port}: the data port ({port} + 1) is out of range; "
                               f"give {names[2]}")
    if port != 0 and port == grpc_port:
        raise WebViewError(f"{command}: {names[1]} and {names[2]} are both {port}: the page and the data need a "
                           "port each")
    family = socket.AF_INET6 if ipaddress.ip_address(bind).version == 6 else socket.AF_INET
    holders = []
    try:  # held open together, so two free ports asked for are two different ones
        chosen = [_claim(family, bind, value, f"{command}: {name}", f"{command}: {names[0]}", holders)
                  for name, value in ((names[1], port), (data_name, grpc_port))]
    finally:
        for holder in holders:
            holder.close()
    return WebAddress(bind, chosen[0], chosen[1])


def _claim(family, bind: str, port: int, option: str, bind_option: str, holders: list) -> int:
    """Bind (bind, port) as the server will (SO_REUSEADDR, as rerun's server does), keep it in ``holders``."""
    holder = socket.socket(family, socket.SOCK_STREAM)
    holders.append(holder)
    holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        holder.bind((bind, port))
    except OSError as error:
        where = f"{bind}:{port}" if family == socket.AF_INET else f"[{bind}]:{port}"
        if error.errno == errno.EADDRINUSE:
            raise WebViewError(f"{option} {port}: {where} is in use (another viewer?); choose another port") from None
        if error.errno == errno.EADDRNOTAVAIL:
            raise WebViewError(f"{bind_option} {bind}: not an address of this machine") from None
        if error.errno == errno.EACCES:
            raise WebViewError(f"{option} {port}: not allowed to listen on {where} (ports below 1024 need "
                               "root)") from None
        raise WebViewError(f"{option} {port}: cannot listen on {where} ({error.strerror})") from None
    return holder.getsockname()[1]


def rerun_program() -> Path:
    """The ``rerun`` program that rerun-sdk installs (its binary itself: the script in a venv's
    bin is a Python wrapper that would outlive its child when stopped)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return Path(os.environ["RERUN_CLI_PATH"])
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        raise WebViewError("no rerun program found (pip install rerun-sdk)")
    program = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    if not program.is_file():
        raise WebViewError(f"no rerun program at {program} (reinstall rerun-sdk)")
    return program


def _parent_death_signal():
    """For the child, before it runs the server: SIGTERM when duckiesim dies, even by SIGKILL
    (Linux's PR_SET_PDEATHSIG). Looked up here, in the parent: the child only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, int(signal.SIGTERM))


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class WebViewer:
    """The web viewer's servers, as a context manager: started on entry (listening when it returns),
    stopped on exit. They serve what rerun SDKs send to ``address.sdk_url``, keeping up to
    ``memory_bytes`` of it for browsers that connect later."""

    def __init__(self, address: WebAddress, memory_bytes: int = MIN_SERVER_MEMORY):
        self.address = address
        self.memory_bytes = max(int(memory_bytes), MIN_SERVER_MEMORY)
        self._process: subprocess.Popen | None = None
        self._log = None

    @property
    def url(self) -> str:
        return self.address.url

    def __enter__(self) -> WebViewer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def command(self) -> list[str]:
        a = self.address
        mebibytes = -(-self.memory_bytes // (1 << 20))
        command = [str(rerun_program()), "--serve-web", "--bind", a.bind, "--port", str(a.grpc_port),
                   "--web-viewer-port", str(a.port), "--server-memory-limit", f"{mebibytes}MiB"]
        if not ipaddress.ip_address(a.bind).is_loopback:  # the page's origin is not localhost: let it in
            command += ["--cors-allow-origin", f"http://*:{a.port}"]
        return command

    def start(self) -> None:
        command = self.command()
        self._log = tempfile.TemporaryFile(prefix="duckiesim-webview-")
        self._process = subprocess.Popen(
            command, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
            start_new_session=True,  # a Ctrl-C at the terminal reaches duckiesim, which stops it in order
            preexec_fn=_parent_death_signal())
        try:
            self._wait_until_listening()
        except BaseException:
            self.stop()
            raise

    def _wait_until_listening(self) -> None:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        waiting = {self.address.port, self.address.grpc_port}
        while waiting:
            if self._process.poll() is not None:
                raise WebViewError(f"the rerun web viewer did not start (status {self._process.returncode}): "
                                   f"{self.last_words()}")
            if time.monotonic() > deadline:
                raise WebViewError(f"the rerun web viewer did not listen within {STARTUP_TIMEOUT_S:.0f} s: "
                                   f"{self.last_words()}")
            for port in list(waiting):
                with contextlib.suppress(OSError), socket.create_connection((self.address.local_host, port), 0.5):
                    waiting.discard(port)
            if waiting:
                time.sleep(0.1)

    def alive(self) -> bool:
        return self._process is not None and self._process.poll() is None

    def last_words(self) -> str:
        """The server's last error line (or its last line), for a message."""
        if self._log is None:
            return "no output"
        self._log.seek(0)
        lines = [_ANSI.sub("", line).strip() for line in self._log.read().decode(errors="replace").splitlines()]
        lines = [line for line in lines if line]
        errors = [line for line in lines if " ERROR " in f" {line} " or "error:" in line.lower()]
        return (errors or lines or ["no output"])[-1][:300]

    def wait(self) -> None:
        """Until the server ends or a signal (Ctrl-C: KeyboardInterrupt) arrives; a server that ends
        by itself is an error."""
        while self.alive():
            time.sleep(0.2)
        raise WebViewError(f"the rerun web viewer stopped by itself (status {self._process.returncode}): "
                           f"{self.last_words()}")

    def stop(self) -> None:
        process, self._process = self._process, None
        if process is not None and process.poll() is None:
            process.terminate()
            try:
                process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if self._log is not None:
            self._log.close()
            self._log = None


def serve_after_run(viewer: WebViewer) -> None:
    """A finished run's viewer keeps serving (the page can be opened, or reloaded, after the run)
    until Ctrl-C or SIGTERM, which end it cleanly here."""
    print(f"duckiesim: the run has ended; still serving it at {viewer.url} (Ctrl-C stops)", file=sys.stderr,
          flush=True)
    try:
        viewer.wait()
    except KeyboardInterrupt:
        print("duckiesim: stopped serving the web viewer", file=sys.stderr)


def serve(recording: Path, address: WebAddress, announce) -> None:
    """Serve ``recording`` until Ctrl-C or SIGTERM (KeyboardInterrupt, which propagates);
    ``announce(viewer)`` once it listens and the file is on its way."""
    import rerun as rr
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        application_id = RrdReader(str(recording)).recordings()[0].application_id
    # room for the whole file (the relay holds what it was sent in memory)
    with WebViewer(address, memory_bytes=2 * recording.stat().st_size) as viewer:
        stream = rr.RecordingStream(application_id)
        stream.connect_grpc(address.sdk_url)
        try:
            stream.log_file_from_path(recording)  # the file as it is: its recording and its layout
            announce(viewer)
            viewer.wait()
        finally:
            _close(stream)  # before the server stops, which the stream would report as an error


def _close(stream) -> None:
    try:
        stream.flush(timeout_sec=2.0)
    except RuntimeError:
        pass
    stream.disconnect()
