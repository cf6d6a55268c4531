"""`pickbrain serve [--host H] [--port P]`: run the HTTP service (uvicorn, one process; planning runs in
its worker pool). Configuration comes from the environment (`service.api.settings`); with no API keys it
runs in development mode and only listens on a loopback address."""
from __future__ import annotations

import ipaddress
import logging
import sys


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args) -> int:
    import uvicorn

    from service.api.app import create_app
    from service.api.settings import Settings

    settings = Settings()
    if settings.keys_by_role == [] and not _is_loopback(args.host):
        print(f"pickbrain serve: no API keys configured (PICKBRAIN_API_KEYS): development mode only listens on "
              f"127.0.0.1, not {args.host}", file=sys.stderr)
        return 2
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level,
                access_log=args.access_log, timeout_graceful_shutdown=10)
    return 0


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the planning service (HTTP)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.add_argument("--access-log", action="store_true", help="log every request")
    p.set_defaults(func=run)
