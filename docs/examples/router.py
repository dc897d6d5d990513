"""A zenoh router in Python, for multi-host runs (``zenohd`` is not on PyPI; eclipse-zenoh is).

    python docs/examples/router.py docs/examples/router.json5          # TLS + access control
    python docs/examples/router.py --listen tcp/0.0.0.0:7447           # plain TCP, trusted network

It opens one session in router mode and routes between every client and peer until Ctrl-C / SIGTERM.
``--listen`` replaces the config file's listen endpoints. Without a config file multicast scouting is off.
"""

import argparse
import json
import signal
import threading

import zenoh


def main(argv: list[str] | None = None) -> int:
    """Run the router until SIGINT or SIGTERM."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config", nargs="?", help="zenoh JSON5 config file (for example router.json5)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on")
    args = p.parse_args(argv)

    if args.config:
        conf = zenoh.Config.from_file(args.config)
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", '"router"')
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        print(f"router {session.info.zid()} ready on {conf.get_json('listen/endpoints')}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
