"""`duckiesim view` and `run --web` serve rerun's web viewer on a machine without a display: a
headless Chromium (software rasterizer, no GPU) opens the printed URL, and its screenshot must show
the map view (scan inliers, the estimate's footprint) and the plots (the error series' colours) where
the layout puts them, which the viewer's page without data does not; Ctrl-C ends the server cleanly.
Bad input (a missing path, a file that is not a recording, a folder without one, a busy port) is one
line and status 2. Only the browser tests skip where Chromium or playwright is missing."""

import contextlib
import io
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from duckiesim import webview
from duckiesim.cli import main

CHROMIUM = os.environ.get("DUCKIESIM_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
# no sandbox (root in CI), no GPU: WebGL on SwiftShader; nothing in the background (a closed network)
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
VIEWPORT = {"width": 1280, "height": 800}
LOAD_TIMEOUT_S = 120.0
KEPT = Path(os.environ.get("DUCKIESIM_WEBVIEW_PNG_DIR", "")) if os.environ.get("DUCKIESIM_WEBVIEW_PNG_DIR") else None

# colours viz.py draws with
INLIER = (40, 220, 220)  # scan points that matched the map
ESTIMATE = (230, 60, 60)  # the estimate's footprint and ellipse (and the yaw error series)
SERIES = {"|xy|": (200, 60, 200), "x": (230, 120, 60), "y": (60, 160, 230)}  # position error series


def _browser_missing() -> str | None:
    if not Path(CHROMIUM).exists():
        return f"no Chromium at {CHROMIUM} (apt-get install chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright; the system's Chromium is used)"
    return None


needs_browser = pytest.mark.skipif(_browser_missing() is not None, reason=_browser_missing() or "")


def _free_port_pair() -> int:
    """A port P with P + 1 free too (the page and its data)."""
    for _ in range(50):
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        if port < 65535 and _free(port) and _free(port + 1):
            return port
    raise RuntimeError("no free pair of ports")


def _free(port: int) -> bool:
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _listening(port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.5):
        return True
    return False


class _Process:
    """duckiesim in a subprocess, its output read line by line as it comes (a thread per stream)."""

    def __init__(self, *args: str):
        self.popen = subprocess.Popen([sys.executable, "-m", "duckiesim.cli", *args], stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True)
        self.lines = {"out": queue.Queue(), "err": queue.Queue()}
        self.seen = {"out": [], "err": []}
        self.readers = [threading.Thread(target=self._read, args=(stream, self.lines[name]), daemon=True)
                        for name, stream in (("out", self.popen.stdout), ("err", self.popen.stderr))]
        for reader in self.readers:
            reader.start()

    @staticmethod
    def _read(stream, lines: queue.Queue) -> None:
        for line in stream:
            lines.put(line.rstrip("\n"))
        lines.put(None)

    def until(self, name: str, predicate, timeout: float) -> list[str]:
        """Lines of stdout ("out") or stderr ("err") until one satisfies ``predicate``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines[name].get(timeout=0.5)
            except queue.Empty:
                continue
            if line is None:
                self.popen.wait()
                pytest.fail(f"duckiesim ended ({self.popen.returncode}) before the expected line: {self.seen}")
            self.seen[name].append(line)
            if predicate(line):
                return self.seen[name]
        self.popen.kill()
        pytest.fail(f"no expected line on std{name} within {timeout:.0f} s: {self.seen}")

    def interrupt(self) -> tuple[int, str]:
        """Ctrl-C; (exit status, what it wrote on stderr in all)."""
        self.popen.send_signal(signal.SIGINT)
        try:
            status = self.popen.wait(15)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            pytest.fail("duckiesim did not end within 15 s of Ctrl-C")
        for reader in self.readers:
            reader.join(5)
        while not self.lines["err"].empty():
            line = self.lines["err"].get_nowait()
            if line is not None:
                self.seen["err"].append(line)
        return status, "\n".join(self.seen["err"])


def _counts(pixels: np.ndarray, color, tolerance: int = 30) -> int:
    return int((np.abs(pixels.astype(int) - np.array(color)).max(axis=-1) < tolerance).sum())


def view_figures(png: bytes) -> dict:
    """Pixels of the recording's colours in the map view (left 3/5 of the page, as viz's layout
    puts it) and in the plots (the right 2/5)."""
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    height, width = image.shape[:2]
    map_view = image[int(0.08 * height):int(0.95 * height), :int(0.57 * width)]
    plots = image[int(0.05 * height):int(0.78 * height), int(0.62 * width):]
    figures = {"map_inliers": _counts(map_view, INLIER), "map_estimate": _counts(map_view, ESTIMATE),
               "plots_inliers": _counts(plots, INLIER)}
    figures.update({f"plots_{name}": _counts(plots, color) for name, color in SERIES.items()})
    return figures


def shows_the_run(figures: dict) -> bool:
    """The map view draws the scan against the map and the estimate; the plots draw the three
    position error series; the scan is not in the plots (the layout is viz's, not a default one)."""
    return (figures["map_inliers"] >= 150 and figures["map_estimate"] >= 15 and figures["plots_inliers"] < 20
            and all(figures[f"plots_{name}"] >= 60 for name in SERIES))


def _keep(png_path: Path, png: bytes) -> None:
    """Under pytest's tmp_path, and under $DUCKIESIM_WEBVIEW_PNG_DIR if set (to look at)."""
    png_path.write_bytes(png)
    if KEPT is not None:
        KEPT.mkdir(parents=True, exist_ok=True)
        shutil.copy(png_path, KEPT / png_path.name)


def _screenshot_when_shown(browser, url: str, png_path: Path) -> tuple[dict, float]:
    """Open ``url``; screenshot once a second until the view shows the run (or the timeout)."""
    page = browser.new_page(viewport=VIEWPORT)
    start = time.monotonic()
    page.goto(url)
    figures = {}
    while time.monotonic() - start < LOAD_TIMEOUT_S:
        png = page.screenshot()
        figures = view_figures(png)
        if shows_the_run(figures):
            break
        time.sleep(1.0)
    _keep(png_path, png)
    page.close()
    return figures, time.monotonic() - start


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("webview") / "run"
    status = main(["run", "--duration", "2", "--no-progress", "--out", str(folder), "--rrd", str(folder / "run.rrd")])
    assert status == 0
    return folder


@needs_browser
def test_view_serves_a_run_folder_to_a_headless_browser(recorded_run, browser, tmp_path):
    port = _free_port_pair()
    server = _Process("view", str(recorded_run), "--port", str(port))
    url = server.until("out", lambda line: line.startswith("http"), 60)[-1]
    assert url.startswith(f"http://127.0.0.1:{port}/?url=") and f"127.0.0.1%3A{port + 1}%2Fproxy" in url
    try:
        figures, seconds = _screenshot_when_shown(browser, url, tmp_path / "view.png")
        assert shows_the_run(figures), f"the viewer did not show the run within {seconds:.0f} s: {figures} " \
                                       f"(screenshot {tmp_path / 'view.png'})"
        # the same page without its data (the viewer's start page) does not pass
        blank_png = _settled_screenshot(browser, f"http://127.0.0.1:{port}/")
        _keep(tmp_path / "blank.png", blank_png)
        blank = view_figures(blank_png)
        assert not shows_the_run(blank), blank
    finally:
        status, stderr = server.interrupt()
    assert status == 130, stderr
    assert "stopped serving" in stderr and "Traceback" not in stderr and "ERROR" not in stderr, stderr
    assert not _listening(port) and not _listening(port + 1), "the server outlived duckiesim"


def _settled_screenshot(browser, url: str, seconds: float = 6.0) -> bytes:
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(url)
    time.sleep(seconds)
    png = page.screenshot()
    page.close()
    return png


@needs_browser
def test_run_web_streams_the_run_and_keeps_serving(browser, tmp_path):
    port = _free_port_pair()
    out = tmp_path / "run"
    run = _Process("run", "--duration", "2", "--no-progress", "--out", str(out), "--rrd", str(out / "run.rrd"),
                     "--web", f"127.0.0.1:{port}")
    url = run.until("out", lambda line: line.startswith("http"), 120)[-1]
    assert url.startswith(f"http://127.0.0.1:{port}/?url=")
    try:
        lines = run.until("err", lambda line: "still serving" in line, 120)
        assert any("ATE" in line for line in lines), lines  # the run finished and summarized ...
        assert (out / "metrics.json").exists() and (out / "run.rrd").stat().st_size > 10_000  # ... wrote its files
        figures, seconds = _screenshot_when_shown(browser, url, tmp_path / "run_web.png")  # opened after the run
        assert shows_the_run(figures), f"the viewer did not show the run within {seconds:.0f} s: {figures}"
    finally:
        status, stderr = run.interrupt()
    assert status == 0, stderr  # the run was whole: Ctrl-C only ended the serving
    assert "stopped serving" in stderr and "Traceback" not in stderr, stderr
    assert not _listening(port) and not _listening(port + 1)
    from rerun.chunk import RrdReader  # --rrd beside --web: the file holds the run too

    paths = {str(chunk.entity_path) for chunk in RrdReader(str(out / "run.rrd")).stream().to_chunks()}
    assert {"/world/scan", "/world/estimate", "/errors/position/norm"} <= paths


def _one_error_line(capsys, argv) -> str:
    status = main(argv)
    captured = capsys.readouterr()
    assert status == 2, captured
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("duckiesim: error: "), captured.err
    assert captured.out == ""
    return lines[0]


def test_view_refuses_what_it_cannot_serve(capsys, tmp_path, recorded_run):
    assert "no such file or folder" in _one_error_line(capsys, ["view", str(tmp_path / "nosuch")])
    (tmp_path / "notes.rrd").write_text("hello\n")
    assert "not a rerun recording" in _one_error_line(capsys, ["view", str(tmp_path / "notes.rrd")])
    (tmp_path / "cut.rrd").write_bytes(b"RRF2" + bytes(60))
    assert "damaged rerun recording" in _one_error_line(capsys, ["view", str(tmp_path / "cut.rrd")])
    empty = tmp_path / "results"
    empty.mkdir()
    (empty / "metrics.json").write_text("{}")
    line = _one_error_line(capsys, ["view", str(empty)])
    assert "holds no rerun recording" in line and f"--rrd {empty / 'run.rrd'}" in line, line
    assert "argument --port" in _one_error_line(capsys, ["view", str(empty), "--port", "70000"])
    line = _one_error_line(capsys, ["view", str(recorded_run), "--bind", "nowhere"])
    assert "view: --bind nowhere: not an IP address" in line, line


def test_a_busy_port_is_one_line(capsys, recorded_run):
    port = _free_port_pair()
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", port))
        holder.listen()
        line = _one_error_line(capsys, ["view", str(recorded_run / "run.rrd"), "--port", str(port)])
        assert f"--port {port}: 127.0.0.1:{port} is in use" in line, line
        line = _one_error_line(capsys, ["view", str(recorded_run), "--port", str(port - 1)])
        assert "its data port" in line and f"{port}: 127.0.0.1:{port} is in use" in line, line
        line = _one_error_line(capsys, ["run", "--duration", "1", "--web", str(port)])  # before any work
        assert f"run: --web {port}: 127.0.0.1:{port} is in use" in line, line
    assert "--web and --spawn" in _one_error_line(capsys, ["run", "--web", "--spawn"])


def test_web_option_values():
    assert webview.parse_web_option("") == (None, None)
    assert webview.parse_web_option("8080") == (None, 8080)
    assert webview.parse_web_option("0.0.0.0:8080") == ("0.0.0.0", 8080)
    assert webview.parse_web_option("0.0.0.0") == ("0.0.0.0", None)
    assert webview.parse_web_option("[::1]:8080") == ("::1", 8080)
    assert webview.parse_web_option("::1") == ("::1", None)
    for bad in ("host:port", "1.2.3.4:99999", "[::1", "1.2.3.4:"):
        with pytest.raises(webview.WebViewError):
            webview.parse_web_option(bad)
    address = webview.WebAddress("0.0.0.0", 9090, 9091)
    assert address.sdk_url == "rerun+http://127.0.0.1:9091/proxy"  # this machine streams to itself ...
    assert address.url.startswith(f"http://{socket.gethostname()}:9090/?url=")  # ... a browser elsewhere opens this
    ipv6 = webview.WebAddress("::1", 9090, 9091)
    assert ipv6.url.startswith("http://[::1]:9090/?url=rerun%2Bhttp%3A%2F%2F%5B%3A%3A1%5D%3A9091")
