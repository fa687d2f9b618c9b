"""``fluorokin view STUDY [--port P] [--host H]`` and the browser half of ``fluorokin demo``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["add_view_parser", "cmd_view", "serve", "host_warning", "DEFAULT_HOST", "DEFAULT_PORT"]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
_LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1"}


def host_warning(host: str) -> str | None:
    """The warning printed when the viewer listens on anything but the loopback interface."""
    if host in _LOCAL_HOSTS:
        return None
    return (f"warning: listening on {host}: anyone who can reach this machine on that interface can open the "
            "study, change its poses and download its data (there is no login). Use the default 127.0.0.1 and an "
            "SSH tunnel unless this network is trusted.")


def serve(study, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, user: str | None = None, echo=print,
          run_for_s: float | None = None) -> int:
    """Open ``study`` in the viewer, print its URL and serve until Ctrl-C (or ``run_for_s`` seconds)."""
    from .app import FluorokinApp

    warning = host_warning(host)
    if warning:
        print(warning, file=sys.stderr)
    app = FluorokinApp(study, host=host, port=port, user=user)
    echo(f"fluorokin viewer: {app.study.name} ({app.n_frames} frames, cameras {', '.join(app.camera_names)}, "
         f"bones {', '.join(app.bones)})")
    echo(f"open {app.url} in a browser (Ctrl-C stops the viewer)")
    sys.stdout.flush()
    try:
        deadline = None if run_for_s is None else time.monotonic() + run_for_s
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2)
    except KeyboardInterrupt:
        echo("stopping the viewer")
    finally:
        app.stop()
    return 0


def cmd_view(args) -> int:
    folder = Path(args.study)
    return serve(folder, host=args.host, port=args.port, user=args.user,
                 run_for_s=getattr(args, "run_for", None))


def add_view_parser(sub) -> None:
    p = sub.add_parser("view", help="open a study in the browser viewer (prints the URL)")
    p.add_argument("study", help="study folder (made by `fluorokin session new` or `fluorokin demo`)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="port (default: %(default)s; 0 picks a free one)")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="interface to listen on (default: %(default)s, this machine only; anything else warns)")
    p.add_argument("--user", help="analyst name recorded with every change (default: $FLUOROKIN_USER or login)")
    p.add_argument("--run-for", type=float, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_view)




def add_demo_arguments(p) -> None:
    """The viewer options of ``fluorokin demo`` (its ``--out`` and ``--frames`` are the demo's own)."""
    p.add_argument("--terminal", "--no-browser", dest="terminal", action="store_true",
                   help="run the demo in the terminal (synthesis, edges and contour check, overlay images) "
                        "instead of opening it in the browser viewer")
    p.add_argument("--fresh", action="store_true", help="rebuild the demo study even if one is there")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="viewer port (default: %(default)s)")
    p.add_argument("--host", default=DEFAULT_HOST, help="viewer interface (default: %(default)s)")
    p.add_argument("--run-for", type=float, default=None, help=argparse.SUPPRESS)
