"""Quickstart: wrap the tiny reference host in one line, colour a room, train a few steps, generate, save/reload.

    python examples/quickstart.py [--out OUT] [--steps 4]

The same as ``spatiallm-rgbb quickstart``; the code is in ``spatiallm_rgbb/quickstart.py``.
"""

import argparse
import sys

from spatiallm_rgbb.quickstart import register, run

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="quickstart")
    register(parser.add_subparsers(dest="command"))
    sys.exit(run(parser.parse_args(["quickstart", *sys.argv[1:]])))
