"""``python -m app.service [--host H] [--port P]``: the same as ``tensor-coord serve``."""

import sys

from app.cli import main

sys.exit(main(["serve", *sys.argv[1:]]))
