"""Console entry point ``spatiallm-rgbb <command>``.

Each command lives in the module that does its job and exposes ``register(subparsers)`` (adds its parser) and a
``run(args) -> int``; this file only wires them together. Heavy dependencies (open3d, matplotlib) are imported
inside the commands that need them.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import List, Optional, Sequence, Tuple

# (module, register function, run function)
COMMANDS: Tuple[Tuple[str, str, str], ...] = (
    ("spatiallm_rgbb.quickstart", "register", "run"),
    ("spatiallm_rgbb.data.colorize", "register", "run"),
    ("spatiallm_rgbb.infer", "register", "run"),
    ("spatiallm_rgbb.eval.command", "register", "run"),
    ("spatiallm_rgbb.eval.command", "register_controllability", "run_controllability"),
    ("spatiallm_rgbb.bench.command", "register", "run"),
)


def build_parser(commands: Sequence[Tuple[str, str, str]] = COMMANDS) -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="spatiallm-rgbb",
        description="Coarse semantic (RGBB) injection for SpatialLM-style point-LLM pipelines.",
    )
    parser.add_argument("--version", action="version", version=f"spatiallm-rgbb {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="<command>")
    for module_name, register_name, run_name in commands:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name and module_name.startswith(err.name):  # the command's own module is not part of this build
                continue
            raise
        sub = getattr(module, register_name)(subparsers)
        sub.set_defaults(_run=getattr(module, run_name))
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
