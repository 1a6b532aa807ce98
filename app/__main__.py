"""``python -m app [--host H] [--port P] [--scene FILE] [--workers N]``: as ``portopt serve``."""

from __future__ import annotations

import argparse
import sys

from portopt_core.errors import PortOptError
from portopt_core.scene import default_scene, load_scene


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m app", description="Serve the portopt page.")
    ap.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    ap.add_argument("--port", type=int, default=8080, help="TCP port (default 8080; 0 = any)")
    ap.add_argument("--scene", help="scene JSON (default: the shipped default scene)")
    ap.add_argument("--workers", type=int, default=None, help="search worker processes")
    args = ap.parse_args(argv)
    try:
        scene = load_scene(args.scene) if args.scene else default_scene()
    except PortOptError as err:
        print(f"error: --scene: {err}", file=sys.stderr)
        return 2
    from .server import serve

    serve(scene, host=args.host, port=args.port, workers=args.workers, block=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
