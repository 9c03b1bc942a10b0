"""``drs console``: the surgeon's console on its own, in the foreground, joined to the running
system (``--connect``, ``DRS_ZENOH_CONNECT``, else the endpoints of ``deploy/launch.yaml``).
``drs up`` starts the same service under supervisord with the others."""

from __future__ import annotations

import argparse


def cmd_console(args: argparse.Namespace) -> int:
    """Serve the console page until Ctrl-C."""
    from common.bus import BusConfig
    from common.config import load_config
    from common.service import DEPLOY_DIR
    from services.console.config import ConsoleConfig
    from services.console.service import run

    from .. import launch

    overrides = list(args.set)
    for name in ("host", "port", "token_file"):
        value = getattr(args, name)
        if value is not None:
            overrides.append(f"{name}={value}")
    cfg = load_config(ConsoleConfig, DEPLOY_DIR / "console.yaml", overrides)
    env = args.env
    connect = args.connect or env.zenoh_connect or launch.load_launch_config().endpoints()
    print(f"drs console: http://{cfg.host}:{cfg.port}/ (Ctrl-C stops it)", flush=True)
    return run(cfg, BusConfig(connect=connect, config_file=env.zenoh_config, key_prefix=env.key_prefix))


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``console``."""
    p = sub.add_parser("console", help="serve the surgeon's console (web page) for the running system")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1; others need --token-file)")
    p.add_argument("--port", type=int, default=None, help="HTTP port (default 8470)")
    p.add_argument("--token-file", default=None, help="file holding the access token")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override deploy/console.yaml (services/console/config.py)")
    p.set_defaults(func=cmd_console)
