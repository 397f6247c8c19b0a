"""A local Prefect server (SQLite, loopback, analytics off) and a process worker, started in the background,
health-checked, deployed from prefect.yaml, and stopped again by the process ids they were started with.

State lives in one folder (default .actloc/ at the project root): prefect/ (PREFECT_HOME and the database),
server.log, worker.log, services.json (pids, URL) and prefect.env (`source` it to point the prefect CLI here).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from pipeline.errors import InputError, StageFailed
from pipeline.procs import alive

POOL = "actloc-process"
PROJECT = Path(__file__).resolve().parent.parent  # where prefect.yaml lives


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _prefect() -> str:
    return str(Path(sys.executable).with_name("prefect"))


def prefect_env(home: Path, api_url: str | None = None) -> dict[str, str]:
    """Environment for every process of this local setup."""
    home = Path(home).resolve()
    env = {
        "PREFECT_HOME": str(home / "prefect"),
        "PREFECT_API_DATABASE_CONNECTION_URL": f"sqlite+aiosqlite:///{home / 'prefect' / 'prefect.db'}",
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_SERVER_API_HOST": "127.0.0.1",
        "PREFECT_CLI_PROMPT": "false",
        "DO_NOT_TRACK": "1",
    }
    if api_url:
        env["PREFECT_API_URL"] = api_url
    return env


def _healthy(api_url: str) -> bool:
    try:
        with urllib.request.urlopen(f"{api_url}/health", timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


def _wait_gone(pid: int, timeout_s: float) -> bool:
    """Wait until ``pid`` has exited, reaping it where this process is its parent (tests start and stop the services
    in one process: an unreaped child stays a zombie, and its pid exists); True once it is gone."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if os.waitpid(pid, os.WNOHANG)[0] == pid:
                return True  # our child, reaped
        except ChildProcessError:  # not our child (or reaped already): its own parent, or init, reaps it
            if not alive(pid):
                return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)


def _tail(path: Path, n: int = 20) -> str:
    return "\n".join(path.read_text(errors="replace").splitlines()[-n:]) if path.exists() else "(no log)"


def _run(args: list[str], env: dict, what: str) -> str:
    p = subprocess.run(args, cwd=PROJECT, env=os.environ | env, capture_output=True, text=True, timeout=300)
    if p.returncode != 0:
        raise StageFailed(what, f"`{' '.join(args[1:])}` exited {p.returncode}: {(p.stdout + p.stderr)[-2000:]}")
    return p.stdout


def status(home: Path) -> dict:
    f = Path(home) / "services.json"
    if not f.exists():
        return {"running": False, "home": str(Path(home).resolve())}
    s = json.loads(f.read_text())
    s["server_alive"], s["worker_alive"] = alive(s["server_pid"]), bool(s.get("worker_pid")) and alive(s["worker_pid"])
    s["healthy"] = s["server_alive"] and _healthy(s["api_url"])
    s["running"] = s["healthy"]
    return s


def start(home: Path, port: int = 4200, worker: bool = True, deploy: bool = True, timeout_s: float = 120.0) -> dict:
    """Start server (+ deploy + worker); returns services.json's content. Refuses to start twice."""
    home = Path(home).resolve()
    cur = status(home)
    if cur["running"]:
        raise InputError(home, f"already runs a Prefect server at {cur['api_url']}", "Run `actloc server stop` first, or use another --home.")
    (home / "prefect").mkdir(parents=True, exist_ok=True)
    port = port or _free_port()
    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", port)) == 0:
            raise InputError(f"--port {port}", "is in use on 127.0.0.1", "Pick another port, or --port 0 for a free one.")
    api_url = f"http://127.0.0.1:{port}/api"
    env = prefect_env(home, api_url)
    log = home / "server.log"
    with open(log, "ab") as out:
        server = subprocess.Popen(
            [_prefect(), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
            cwd=PROJECT, env=os.environ | env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    state = {"home": str(home), "api_url": api_url, "port": port, "server_pid": server.pid, "worker_pid": None, "pool": POOL}
    (home / "services.json").write_text(json.dumps(state, indent=1))
    deadline = time.monotonic() + timeout_s
    while not _healthy(api_url):
        if server.poll() is not None:
            raise StageFailed("server", f"prefect server exited {server.returncode}; {log}:\n{_tail(log)}")
        if time.monotonic() > deadline:
            stop(home)
            raise StageFailed("server", f"no healthy answer from {api_url}/health in {timeout_s:.0f} s; {log}:\n{_tail(log)}")
        time.sleep(0.5)
    (home / "prefect.env").write_text(
        "".join(f"export {k}={v}\n" for k, v in env.items() if k in ("PREFECT_API_URL", "PREFECT_HOME", "PREFECT_SERVER_ANALYTICS_ENABLED"))
    )
    if deploy:
        pools = _run([_prefect(), "work-pool", "ls"], env, "work-pool")
        if POOL not in pools:
            _run([_prefect(), "work-pool", "create", POOL, "--type", "process"], env, "work-pool")
        _run([_prefect(), "--no-prompt", "deploy", "--all"], env, "deploy")
    if worker:
        wlog = home / "worker.log"
        with open(wlog, "ab") as out:
            w = subprocess.Popen(
                [_prefect(), "worker", "start", "--pool", POOL, "--type", "process", "--name", f"actloc-{port}"],
                cwd=PROJECT, env=os.environ | env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip
        state["worker_pid"] = w.pid
        (home / "services.json").write_text(json.dumps(state, indent=1))
        while "started" not in (wlog.read_text(errors="replace") if wlog.exists() else ""):
            if w.poll() is not None:
                raise StageFailed("worker", f"prefect worker exited {w.returncode}; {wlog}:\n{_tail(wlog)}")
            if time.monotonic() > deadline:
                raise StageFailed("worker", f"worker did not start in {timeout_s:.0f} s; {wlog}:\n{_tail(wlog)}")
            time.sleep(0.5)
    return state


def stop(home: Path, timeout_s: float = 15.0) -> dict:
    """Stop the worker, then the server, by their recorded process groups (TERM, then KILL); returns once each
    process is gone (reaped where it is this process's child)."""
    home = Path(home).resolve()
    f = home / "services.json"
    if not f.exists():
        return {"stopped": [], "home": str(home)}
    s = json.loads(f.read_text())
    stopped = []
    for key in ("worker_pid", "server_pid"):
        pid = s.get(key)
        if not pid or not alive(pid):
            continue
        for sig, wait_s in ((signal.SIGTERM, timeout_s), (signal.SIGKILL, timeout_s)):
            try:
                os.killpg(pid, sig)
            except ProcessLookupError:
                break
            if _wait_gone(pid, wait_s):
                break
        else:
            raise StageFailed("server", f"{key.removesuffix('_pid')} (pid {pid}) survived SIGTERM and SIGKILL; see {home}")
        stopped.append(key.removesuffix("_pid"))
    f.unlink()
    return {"stopped": stopped, "home": str(home)}
