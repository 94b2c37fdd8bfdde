"""Helpers of the service tests: a real ``defectfix serve`` process, PostgreSQL databases, maps.

Every server listens on 127.0.0.1 only, and every request has a timeout.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx

from defectfix.defects import DefectMap

WRITE_KEY = "test-write-key"
READ_KEY = "test-read-key"
WRITE = {"X-API-Key": WRITE_KEY}
# Load-test numbers and dashboard screenshots go to benchmarks/results/ only when asked
# (DEFECTFIX_RECORD_RESULTS=1), so an ordinary test run leaves the checkout clean.
RESULTS = (Path(__file__).resolve().parent.parent / "benchmarks" / "results"
           if os.environ.get("DEFECTFIX_RECORD_RESULTS") == "1"
           else Path(tempfile.gettempdir()) / f"defectfix-test-results-{os.getpid()}")

# Cheap corrections: the 160 x 90 'small' geometry, two pupils, one image, three iterations.
FAST_ENV = {
    "DEFECTFIX_CORRECTION__ITERATIONS": "3",
    "DEFECTFIX_CORRECTION__PUPIL_OFFSETS_MM": "[[0, 0], [1, 0]]",
    "DEFECTFIX_CORRECTION__TEST_IMAGES": '["astronaut"]',
    "DEFECTFIX_JOB_POLL_S": "0.1",
    "DEFECTFIX_JOB_LEASE_S": "3",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServiceProcess:
    """``defectfix serve`` in a subprocess (its own process group), on a random loopback port.

    Parameters
    ----------
    data_dir : Path
        The server's data folder (SQLite file and artifacts unless overridden).
    database_url : str, optional
    env : dict, optional
        Extra environment (on top of :data:`FAST_ENV` and the API keys).
    """

    def __init__(self, data_dir: Path, *, database_url: str | None = None, env: dict | None = None):
        self.data_dir = Path(data_dir)
        self.database_url = database_url
        self.env = {**FAST_ENV, "DEFECTFIX_API_KEYS": WRITE_KEY, "DEFECTFIX_READ_API_KEYS": READ_KEY,
                    **(env or {})}
        self.process: subprocess.Popen | None = None
        self.port: int | None = None
        self.log_path = self.data_dir / "server.log"
        self.starts = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def client(self, **kwargs) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0, **kwargs)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def start(self, timeout: float = 60.0) -> "ServiceProcess":
        self.data_dir.mkdir(parents=True, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if not k.startswith("DEFECTFIX_") or k == "DEFECTFIX_CACHE_DIR"}
        env.update(self.env)
        for attempt in range(3):
            self.port = free_port()
            args = [sys.executable, "-c", "from defectfix.cli import main; main()", "serve",
                    "--host", "127.0.0.1", "--port", str(self.port), "--data-dir", str(self.data_dir),
                    "--log-level", "info"]
            if self.database_url:
                args += ["--database-url", self.database_url]
            self.starts += 1
            with open(self.log_path, "a") as log:
                log.write(f"\n==== start {self.starts} on port {self.port}\n")
                log.flush()
                self.process = subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT,
                                                stdin=subprocess.DEVNULL, start_new_session=True)
            if self._wait_ready(timeout):
                return self
            if "address already in use" not in self.log().lower():
                break
        self.stop()
        raise RuntimeError(f"server did not become ready; log:\n{self.log()[-4000:]}")

    def _wait_ready(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                return False
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/v1/ready", timeout=2.0).status_code == 200:
                    return True
            time.sleep(0.1)
        return False

    def kill(self) -> None:
        """SIGKILL the server process alone (a crash); its pool processes die with it."""
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=10)

    def group_alive(self) -> bool:
        try:
            os.killpg(self.process.pid, 0)
        except ProcessLookupError:
            return False
        return True

    def wait_group_gone(self, timeout: float = 15.0) -> bool:
        """Wait until no process of the server's group is left (killed children take a moment)."""
        deadline = time.monotonic() + timeout
        while self.group_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        return not self.group_alive()

    def stop(self) -> None:
        """SIGTERM (graceful), then SIGKILL to the whole process group."""
        if self.process is None:
            return
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                pass
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.process.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=10)
        self.wait_group_gone()


@contextlib.contextmanager
def running_service(data_dir, **kwargs):
    server = ServiceProcess(data_dir, **kwargs)
    try:
        yield server.start()
    finally:
        server.stop()


@contextlib.contextmanager
def running_service_on(database: str, data_dir, **kwargs):
    """:func:`running_service` on ``'sqlite'`` (its file under ``data_dir``) or ``'postgresql'``
    (a fresh database on the local server, dropped afterwards)."""
    if database == "sqlite":
        with running_service(data_dir, **kwargs) as server:
            yield server
    else:
        with postgres_database(require_postgres()) as url, \
                running_service(data_dir, database_url=url, **kwargs) as server:
            yield server


# --------------------------------------------------------------------------------------------
# PostgreSQL
# --------------------------------------------------------------------------------------------


def postgres_admin() -> str | None:
    """A conninfo for the local PostgreSQL (127.0.0.1:5432) that may create databases, or None."""
    import psycopg

    for user in ("postgres", "root", os.environ.get("USER") or ""):
        for dbname in ("test", "postgres"):
            conninfo = f"host=127.0.0.1 port=5432 user={user} dbname={dbname} connect_timeout=3"
            with contextlib.suppress(psycopg.Error):
                with psycopg.connect(conninfo, autocommit=True) as conn:
                    conn.execute("SELECT 1")
                return conninfo
    return None


@contextlib.contextmanager
def postgres_database(admin: str):
    """Create a fresh database, yield its SQLAlchemy URL, drop it (with its connections) at the end."""
    import psycopg
    from psycopg import sql

    name = f"defectfix_test_{uuid.uuid4().hex[:12]}"
    params = dict(item.split("=", 1) for item in admin.split())
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
    try:
        yield f"postgresql+psycopg://{params['user']}@127.0.0.1:5432/{name}"
    finally:
        with psycopg.connect(admin, autocommit=True) as conn:
            conn.execute(sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name)))


def require_postgres():
    """The admin conninfo; skips the test where none runs, except under CI, where it fails."""
    import pytest

    admin = postgres_admin()
    if admin is None:
        message = ("no PostgreSQL on 127.0.0.1:5432 (user postgres or root): apt-get install -y postgresql, "
                   "then start it with trust auth for 127.0.0.1 as .ci/run does")
        if os.environ.get("CI"):
            pytest.fail(message + "; .ci/run must start one")
        pytest.skip(message)
    return admin


# --------------------------------------------------------------------------------------------
# Maps and polling
# --------------------------------------------------------------------------------------------


def small_map(multiplier: float, seed: int) -> DefectMap:
    """A seeded map of the 160 x 90 'small' panel at `multiplier` x the class IV densities.

    With the servers' test settings, 10x corrects to about 49 dB (passes the default 40 dB policy)
    and 100x to about 37 dB (fails it).
    """
    return DefectMap.simulate(160, 90, density_multiplier=multiplier, seed=seed)


def register(client: httpx.Client, serial: str, lot: str, defects: DefectMap, *, geometry="small"):
    return client.post("/v1/panels", headers=WRITE, json={
        "serial": serial, "lot": lot, "geometry": geometry, "defect_map": defects.to_json_dict()})


def wait_job(client: httpx.Client, job_id: int, *, timeout: float = 90.0) -> dict:
    """Poll a job until it succeeded or failed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish in {timeout} s: {job}")


# --------------------------------------------------------------------------------------------
# Headless Chromium (Debian's chromium package)
# --------------------------------------------------------------------------------------------

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars"]


def require_chromium() -> str:
    """Path of the chromium binary; skips where none is installed, except under CI, where it fails."""
    import shutil

    import pytest

    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    message = "no chromium: install it with apt-get update && apt-get install -y chromium"
    if os.environ.get("CI"):
        pytest.fail(message + "; .ci/run must install it")
    pytest.skip(message)


def chromium(binary: str, profile: Path, url: str, *args: str, timeout: float = 90.0) -> str:
    """Run headless Chromium on `url` with a fresh profile; returns its stdout."""
    done = subprocess.run([binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args, url],
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    if done.returncode != 0:
        raise RuntimeError(f"chromium exited {done.returncode}: {done.stderr[-2000:]}")
    return done.stdout


# --------------------------------------------------------------------------------------------
# One raw keep-alive connection (to see whether the server keeps it open)
# --------------------------------------------------------------------------------------------


class RawConnection:
    """HTTP/1.1 over one plain socket to 127.0.0.1: every request reuses it, nothing reconnects.

    ``request`` returns ``(status, headers, body)``; :attr:`closed_by_server` turns true when the
    server answered ``Connection: close`` or hung up, which is what a keep-alive client sees.
    """

    def __init__(self, port: int, timeout: float = 30.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        self.buffer = b""
        self.closed_by_server = False

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def send(self, method: str, path: str, body: bytes = b"", headers: dict | None = None,
             content_length: int | None = None) -> None:
        """Send a request head and `body` (fewer bytes than `content_length` to leave it unfinished)."""
        head = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1",
                f"Content-Length: {len(body) if content_length is None else content_length}"]
        head += [f"{k}: {v}" for k, v in (headers or {}).items()]
        self.sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode() + body)

    def _fill(self) -> None:
        chunk = self.sock.recv(65536)
        if not chunk:
            self.closed_by_server = True
            raise ConnectionError("the server closed the connection")
        self.buffer += chunk

    def read_response(self) -> tuple[int, dict, bytes]:
        while b"\r\n\r\n" not in self.buffer:
            self._fill()
        head, self.buffer = self.buffer.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        if headers.get("transfer-encoding") == "chunked":
            body = b""
            while True:
                while b"\r\n" not in self.buffer:
                    self._fill()
                size_line, self.buffer = self.buffer.split(b"\r\n", 1)
                size = int(size_line.split(b";")[0], 16)
                while len(self.buffer) < size + 2:
                    self._fill()
                body, self.buffer = body + self.buffer[:size], self.buffer[size + 2:]
                if size == 0:
                    break
        else:
            length = int(headers.get("content-length", "0"))
            while len(self.buffer) < length:
                self._fill()
            body, self.buffer = self.buffer[:length], self.buffer[length:]
        if headers.get("connection", "").lower() == "close":
            self.closed_by_server = True
        return status, headers, body

    def request(self, method: str, path: str, body: bytes = b"", headers: dict | None = None):
        self.send(method, path, body, headers)
        return self.read_response()


def process_memory_kib(pid: int) -> dict[str, int]:
    """``VmRSS`` (now) and ``VmHWM`` (peak so far) of a process, in KiB (Linux /proc)."""
    values = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name, _, rest = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            values[name] = int(rest.split()[0])
    return values


def reset_peak_memory(pid: int) -> bool:
    """Reset a process's VmHWM to its current RSS (``clear_refs`` 5); False where not allowed."""
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
    except OSError:
        return False
    return True


class Browser:
    """Headless Chromium driven over the DevTools protocol: one page, real navigation and forms.

    Parameters
    ----------
    binary : str
        From :func:`require_chromium`.
    profile : Path
        A fresh user-data folder (Chromium writes its DevTools port there).
    """

    def __init__(self, binary: str, profile: Path, *, width: int = 1280, height: int = 900, timeout: float = 60.0):
        from websockets.sync.client import connect

        self.timeout = timeout
        profile.mkdir(parents=True, exist_ok=True)
        self.process = subprocess.Popen(
            [binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
             "--remote-allow-origins=*", f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, start_new_session=True)
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while not (port_file.exists() and port_file.read_text().strip()):
            if time.monotonic() > deadline or self.process.poll() is not None:
                self.close()
                raise RuntimeError("chromium did not open its DevTools port")
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        pages = [t for t in httpx.get(f"http://127.0.0.1:{port}/json/list", timeout=10).json() if t["type"] == "page"]
        self.ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout).__enter__()
        self._id = 0
        self.events: list[dict] = []
        for domain in ("Page.enable", "Runtime.enable", "Log.enable"):
            self.call(domain)

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv(timeout=self.timeout))
            if message.get("id") == self._id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self.events.append(message)

    def wait_for(self, event: str) -> dict:
        """The next `event` (e.g. 'Page.loadEventFired'), including one already received."""
        for i, message in enumerate(self.events):
            if message.get("method") == event:
                return self.events.pop(i)
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            message = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if message.get("method") == event:
                return message
            self.events.append(message)
        raise TimeoutError(f"no {event} in {self.timeout} s")

    def _forget(self, event: str) -> None:
        self.events = [m for m in self.events if m.get("method") != event]

    def open(self, url: str) -> None:
        self._forget("Page.loadEventFired")
        self.call("Page.navigate", url=url)
        self.wait_for("Page.loadEventFired")

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def act(self, expression: str) -> None:
        """Run `expression` (a click, a form submit) and wait for the page it loads."""
        self._forget("Page.loadEventFired")
        self.evaluate(expression)
        self.wait_for("Page.loadEventFired")

    def console(self) -> list[str]:
        """Texts of the browser log entries so far (CSP violations show up here)."""
        return [m["params"]["entry"].get("text", "") for m in self.events if m.get("method") == "Log.entryAdded"]

    def screenshot(self, path: Path, *, full_page: bool = True) -> None:
        import base64

        params = {"format": "png"}
        if full_page:
            size = self.call("Page.getLayoutMetrics")["cssContentSize"]
            params.update(captureBeyondViewport=True,
                          clip={"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1})
        path.write_bytes(base64.b64decode(self.call("Page.captureScreenshot", **params)["data"]))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.ws.close()
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.process.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
