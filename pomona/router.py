"""``pomona router``: a zenoh router in a Python process, for hosts without ``zenohd``.

It opens a session in router mode with the given listen endpoints and optional JSON5
config file (TLS, user/password authentication, access control: see docs/DEPLOY.md) and
runs until SIGINT/SIGTERM. With ``eclipse/zenoh`` available (docker compose), prefer the
real router; the config files in ``deploy/zenoh/`` work for both.
"""

from __future__ import annotations

import argparse
import threading

from pomona.common.service import StopOnSignals
from pomona.common.transport import TransportConfig, open_session


def build_config(listen: list[str], config_file: str | None, multicast: bool) -> TransportConfig:
    if not listen and not config_file:
        raise ValueError("a router needs a --listen endpoint (e.g. tcp/0.0.0.0:7447) or a --config file")
    return TransportConfig(mode="router", listen=tuple(listen), config_file=config_file,
                           multicast_scouting=multicast)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="pomona router", description=__doc__)
    parser.add_argument("--listen", action="append", default=[],
                        help="endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7447")
    parser.add_argument("--config", default=None, help="zenoh JSON5 config file (TLS, auth, ACL)")
    parser.add_argument("--multicast", action="store_true", help="also answer multicast scouting")
    args = parser.parse_args(argv)
    listen = args.listen or ([] if args.config else ["tcp/0.0.0.0:7447"])
    cfg = build_config(listen, args.config, args.multicast)
    stop = threading.Event()
    signals = StopOnSignals(stop, "router").install()  # not Event.set() in the handler (see there)
    session = open_session(cfg)
    where = ", ".join(cfg.listen) or f"the endpoints in {cfg.config_file}"
    print(f"[router] zid={session.zid()} listening on {where}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
        signals.restore()
    return 0
