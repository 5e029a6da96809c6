"""``python -m app.service [--host H] [--port P]``: the same as ``tensor-coord serve``."""

import argparse

from .server import run_server

parser = argparse.ArgumentParser(prog="python -m app.service")
parser.add_argument("--host")
parser.add_argument("--port", type=int)
args = parser.parse_args()
run_server(host=args.host, port=args.port)
