"""``camteleop sim-spot``: a simulated Spot with arm that serves Boston Dynamics' gRPC API over TLS.

The unmodified bosdyn-client (and ``--robot spot``) connects to it as to a robot: give the client the printed
port and CA certificate (``--set spot.port=N --set spot.ca_cert=FILE``) and the credentials through
``BOSDYN_CLIENT_USERNAME``/``BOSDYN_CLIENT_PASSWORD``. The password comes from ``CAMTELEOP_SIM_SPOT_PASSWORD``
or is generated and printed once. Each client that acquires the free body lease finds the objects back where the
scene puts them (``camteleop demo --robot spot`` runs each mode on a fresh table; ``--keep-objects`` turns that
off). Runs until Ctrl-C.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from pathlib import Path
from typing import Any

from camteleop.cli._common import add_config_args, config_from_args

PASSWORD_ENV = "CAMTELEOP_SIM_SPOT_PASSWORD"


def register(sub: Any) -> None:
    """Add the command's parser."""
    p = sub.add_parser("sim-spot", help="serve a simulated Spot over the real Spot API", description=__doc__)
    add_config_args(p)
    p.add_argument("--port", type=int, default=0, help="TCP port (default 0: a free one, printed)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--scene", help="simulated scene (default: sim.scene from the config)")
    p.add_argument("--username", default="user", help="the robot's user name (default 'user')")
    p.add_argument("--certs-dir", type=Path, metavar="DIR",
                   help="write the generated CA and server certificate here (default: a temporary folder)")
    p.add_argument("--rpc-delay-s", type=float, default=0.0, metavar="S", help="delay every RPC (test slow links)")
    p.add_argument("--clock-offset-s", type=float, default=0.0, metavar="S",
                   help="robot clock minus host clock (clients must time-sync)")
    p.add_argument("--require-estop", action="store_true",
                   help="motors stay off until an e-stop endpoint is registered (as on a real robot)")
    p.add_argument("--keep-objects", action="store_true",
                   help="leave the objects where the last client put them (default: reset them for each new client)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Serve until Ctrl-C (or until ``stop`` is set); returns 0."""
    import dataclasses

    from camteleop.robots.spot_server import SimSpotOptions, SimSpotServer

    cfg = config_from_args(args)
    sim = cfg.sim if args.scene is None else dataclasses.replace(cfg.sim, scene=args.scene)
    options = SimSpotOptions(sim=sim, clock_offset_s=args.clock_offset_s,
                             require_estop_endpoint=args.require_estop,
                             reset_objects_on_acquire=not args.keep_objects)
    password = os.environ.get(PASSWORD_ENV) or None
    server = SimSpotServer(username=args.username, password=password, host=args.host, port=args.port,
                           options=options, certs_dir=args.certs_dir, rpc_delay_s=args.rpc_delay_s)
    with server:
        lines = [f"sim-spot ready on {server.host}:{server.port} (scene {server.robot.scene_name})",
                 f"  CA certificate: {server.ca_cert}",
                 f"  username: {server.username}"]
        if password is None:
            lines.append(f"  password: {server.password}   (set {PASSWORD_ENV} to choose it)")
        lines.append(f"  connect with: --set spot.hostname={server.host} --set spot.port={server.port} "
                     f"--set spot.ca_cert={server.ca_cert}")
        sys.stdout.write("\n".join(lines) + "\n")
        sys.stdout.flush()
        waiter = stop if stop is not None else threading.Event()
        try:
            while not waiter.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
    return 0
