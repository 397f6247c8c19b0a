"""`actloc server start|stop|status`: a local Prefect server and worker in the background, with the deployments."""

from __future__ import annotations

import json
from pathlib import Path

from actloc.common import add_common, emit, port


def run(args) -> int:
    from flows import server

    if args.server_cmd == "start":
        s = server.start(args.home, port=args.port, worker=not args.no_worker, deploy=not args.no_deploy)
        human = f"Prefect server at {s['api_url']} (pid {s['server_pid']}), worker pid {s['worker_pid']} on pool {s['pool']}.\n"
        human += f"Point the prefect CLI at it:  source {Path(s['home']) / 'prefect.env'}"
    elif args.server_cmd == "stop":
        s = server.stop(args.home)
        human = f"stopped: {', '.join(s['stopped']) or 'nothing was running'}"
    else:
        s = server.status(args.home)
        human = json.dumps(s, indent=1)
    emit(args, s, human)
    return 0 if args.server_cmd != "status" or s["running"] else 1  # status: 1 when not running (3 is a failed quality gate)


def register(sub) -> None:
    sv = sub.add_parser("server", help="local Prefect server + worker in the background").add_subparsers(dest="server_cmd", required=True)
    for name, help_ in (("start", "start server, deploy prefect.yaml, start a worker"), ("stop", "stop them by their pids"), ("status", "are they up?")):
        p = sv.add_parser(name, help=help_)
        p.add_argument("--home", type=Path, default=Path(".actloc"), help="state folder (default .actloc)")
        if name == "start":
            p.add_argument("--port", type=port, default=4200, help="loopback port (0: any free port)")
            p.add_argument("--no-worker", action="store_true")
            p.add_argument("--no-deploy", action="store_true")
        add_common(p, scene=False)
        p.set_defaults(fn=run)
