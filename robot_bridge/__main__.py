"""``python -m robot_bridge --port P --viser-port V [--robot sim|nao --nao-url URL]``."""

from __future__ import annotations

import argparse
import logging

from robot_bridge.server import serve_bridge


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m robot_bridge", description="tlfd robot bridge")
    ap.add_argument("--host", default="127.0.0.1", help="loopback only (default 127.0.0.1)")
    ap.add_argument("--port", type=int, default=8765, help="WebSocket port (0: pick a free one)")
    ap.add_argument(
        "--viser-port", type=int, default=8081, help="3D view port; -1 disables the view"
    )
    ap.add_argument("--robot", choices=("sim", "nao"), default="sim")
    ap.add_argument(
        "--nao-url", default=None, help="NAOqi URL for --robot nao, e.g. tcp://nao.local:9559"
    )
    ap.add_argument(
        "--watchdog-s", type=float, default=2.0, help="stop after this much backend silence"
    )
    ap.add_argument("--state-hz", type=float, default=20.0)
    ap.add_argument("--no-audio", action="store_true", help="do not speak through espeak-ng")
    ap.add_argument("--log-level", default="WARNING")
    args = ap.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    serve_bridge(
        host=args.host,
        port=args.port,
        viser_port=None if args.viser_port < 0 else args.viser_port,
        robot=args.robot,
        nao_url=args.nao_url,
        watchdog_s=args.watchdog_s,
        state_hz=args.state_hz,
        speak_aloud=not args.no_audio,
    )


if __name__ == "__main__":
    main()
