"""`inclet-encoder serve [--host H] [--port P]`."""

import argparse
import logging

from inclet.encoder.settings import EncoderSettings
from inclet.shared.http import serve
from inclet.shared.settings import load_settings


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="inclet-encoder", description="InCLET encoder service.")
    commands = parser.add_subparsers(dest="command", required=True)
    serve_command = commands.add_parser("serve", help="Run the HTTP service (settings from INCLET_ENCODER_*).")
    serve_command.add_argument("--host", help="Bind address (default: INCLET_ENCODER_HOST or 127.0.0.1).")
    serve_command.add_argument("--port", type=int, help="Port (default: INCLET_ENCODER_PORT or 8000).")
    args = parser.parse_args(argv)

    settings = load_settings(EncoderSettings)
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from inclet.encoder.main import create_app  # after settings: a bad variable fails before torch loads

    serve(create_app(settings), settings, host=args.host or settings.host, port=args.port or settings.port)
