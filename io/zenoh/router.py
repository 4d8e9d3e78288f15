"""tiwm-router: a Zenoh session in router mode, for the demo and the tests.

Production deployments run zenohd (the eclipse-zenoh pip package ships no router binary).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tiwm.errors import boundary
from tiwm.io.host.process import stop_event
from tiwm.io.zenoh.transport import DEFAULT_ENDPOINT, make_config, open_session


@boundary("tiwm-router")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tiwm-router",
        description="Relay Zenoh traffic between clients and peers (a stand-in for zenohd in demos and tests).",
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"listen on ENDPOINT (repeatable; default {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="a zenoh json5 config (TLS, access control); --listen overrides its endpoints",
    )
    args = p.parse_args(argv)
    stop = stop_event()
    conf = make_config(
        mode="router",
        config_file=args.zenoh_config,
        listen=args.listen or ([DEFAULT_ENDPOINT] if not args.zenoh_config else None),
    )
    session = open_session(conf)
    print(f"tiwm-router: listening on {', '.join(args.listen or [DEFAULT_ENDPOINT])}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    print("tiwm-router: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
