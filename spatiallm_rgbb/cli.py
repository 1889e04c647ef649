"""Console entry point ``spatiallm-rgbb <command>`` (also ``python -m spatiallm_rgbb <command>``).

Each command lives in the module that does its job and exposes ``register(subparsers)`` (adds its parser) and a
``run(args) -> int``; this file only wires them together, lazily: ``spatiallm-rgbb --help`` imports no command
module (no torch), ``spatiallm-rgbb infer ...`` imports only infer's. Every subcommand gets the shared conventions
of :mod:`spatiallm_rgbb.cliutils` (snake_case flags with hidden kebab-case aliases, defaults in the help).

Warnings raised while a command runs are printed as one line ``warning: <message>`` through ``tqdm.write`` (they
never break a progress bar). Errors: the project's clear errors on bad input (ValueError, TypeError, OSError such as FileNotFoundError, a
missing optional dependency) end the command with exit code 2 and one line ``spatiallm-rgbb <command>: error:
<message>`` on stderr, no traceback; anything else with exit code 1, one line and a hint to rerun with
``--debug`` (or ``SPATIALLM_RGBB_DEBUG=1``) for the traceback; Ctrl-C with exit code 130. A closed stdout
(``spatiallm-rgbb eval ... | head``) ends the command quietly with exit code 141 (128 + SIGPIPE, as Unix tools
report it), after the files it writes (commands write their files before they print).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from dataclasses import dataclass
from typing import List, Optional, Sequence

from ._version import __version__
from .cliutils import HelpFormatter, apply_conventions, missing_dependency_message, warnings_as_lines

DEBUG_ENV = "SPATIALLM_RGBB_DEBUG"
#: exceptions that mean "bad input" (exit code 2, the message is the whole story)
CLEAR_ERRORS = (ValueError, TypeError, OSError, KeyError)
#: exit code after the reader of stdout went away (128 + SIGPIPE)
CLOSED_PIPE_EXIT = 141


@dataclass(frozen=True)
class Command:
    """One subcommand: its name, one-line help, and where its ``register`` / ``run`` functions live."""

    name: str
    module: str
    help: str
    register: str = "register"
    run: str = "run"


COMMANDS: tuple = (
    Command("quickstart", "spatiallm_rgbb.quickstart",
            "wrap the tiny reference host, train a few steps, generate, save and reload"),
    Command("colorize", "spatiallm_rgbb.data.colorize",
            "colour a point cloud with its RGBB code (from a layout or labels)"),
    Command("visualize", "spatiallm_rgbb.viz.command",
            "view a cloud, its RGBB code, ground truth and prediction in rerun"),
    Command("infer", "spatiallm_rgbb.infer",
            "predict layouts with a SpatialLM-style host and an RGBB adapter"),
    Command("eval", "spatiallm_rgbb.eval.command",
            "score predicted layouts against ground truth (SpatialLM's F1 at IoU thresholds)"),
    Command("control-eval", "spatiallm_rgbb.eval.command",
            "controllability: does the prediction follow the code under controls",
            register="register_controllability", run="run_controllability"),
    Command("train", "spatiallm_rgbb.recipe.command",
            "fine-tune with SpatialLM's own recipe (its yaml, dataset and tuner) and the RGBB plugin on"),
    Command("bench", "spatiallm_rgbb.bench.command",
            "the synthetic ablation benchmark (variants x seeds, report)"),
    Command("synth", "spatiallm_rgbb.synth.__main__",
            "write a seeded synthetic dataset (PLY + layout + labels + split)"),
)


class CommandImportError(RuntimeError):
    """A registered command's module is missing or does not define its functions (a broken install)."""


def load_command(cmd: Command):
    """Import a command's module; returns ``(register, run)``.

    Raises:
        CommandImportError: the module is not part of this installation or lacks the functions.
        MissingDependency / ImportError: the module needs an optional dependency that is missing.
    """
    try:
        module = importlib.import_module(cmd.module)
    except ModuleNotFoundError as err:
        if err.name and cmd.module.startswith(err.name):
            raise CommandImportError(
                f"command {cmd.name!r}: its module {cmd.module} is missing from this installation "
                "(a broken or partial install: reinstall spatiallm-rgbb)"
            ) from err
        raise
    try:
        return getattr(module, cmd.register), getattr(module, cmd.run)
    except AttributeError as err:
        raise CommandImportError(f"command {cmd.name!r}: {cmd.module} does not define {err.name!r}") from err


def _selected(argv: Sequence[str], commands: Sequence[Command]) -> Optional[Command]:
    names = {c.name: c for c in commands}
    for tok in argv:
        if tok == "--":
            return None
        if not tok.startswith("-"):
            return names.get(tok)
    return None


def build_parser(argv: Optional[Sequence[str]] = None, commands: Optional[Sequence[Command]] = None,
                 load_all: bool = False) -> argparse.ArgumentParser:
    """The ``spatiallm-rgbb`` parser.

    Only the command named in ``argv`` (or every command with ``load_all``, or when ``argv`` is None) has its module
    imported and its full parser registered; the others are listed with their one-line help.
    """
    parser = argparse.ArgumentParser(
        prog="spatiallm-rgbb",
        description="Coarse semantic (RGBB) injection for SpatialLM-style point-LLM pipelines.",
        epilog=f"'spatiallm-rgbb <command> --help' for a command's options; --debug or {DEBUG_ENV}=1 "
               "prints the traceback of an unexpected error.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"spatiallm-rgbb {__version__}")
    parser.add_argument("--debug", action="store_true", help="on an unexpected error, show its traceback")
    subparsers = parser.add_subparsers(dest="command", metavar="<command>")
    commands = COMMANDS if commands is None else commands
    load_all = load_all or argv is None
    chosen = _selected(argv or [], commands)
    for cmd in commands:
        if load_all or cmd is chosen:
            register, run = load_command(cmd)
            sub = register(subparsers)
            sub.set_defaults(_run=run)
        else:
            subparsers.add_parser(cmd.name, help=cmd.help, add_help=False)
    apply_conventions(parser)
    return parser


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, KeyError) and text.startswith(("'", '"')):  # KeyError quotes its message
        text = text[1:-1] if len(text) > 1 and text[-1] == text[0] else text
    return text


def _closed_stdout() -> int:
    """The reader of stdout is gone (``| head``): point stdout at /dev/null so that nothing else fails on it."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # stdout without a file descriptor (a test's StringIO)
        pass
    return CLOSED_PIPE_EXIT


def main(argv: Optional[List[str]] = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), run the command, map errors to exit codes (see the module)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    head = argv.index("--") if "--" in argv else len(argv)
    debug = "--debug" in argv[:head] or bool(os.environ.get(DEBUG_ENV))
    argv = [a for a in argv[:head] if a != "--debug"] + argv[head:]  # --debug is accepted anywhere
    prog = "spatiallm-rgbb"
    try:
        parser = build_parser(argv)
        args = parser.parse_args(argv)
        if args.command:
            prog = f"spatiallm-rgbb {args.command}"
        if getattr(args, "_run", None) is None:
            parser.print_help(sys.stderr)
            return 2
        with warnings_as_lines():
            code = int(args._run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not as a message at interpreter exit
        return code
    except BrokenPipeError:
        return _closed_stdout()
    except KeyboardInterrupt:
        print(f"{prog}: error: interrupted", file=sys.stderr)
        return 130
    except SystemExit:
        raise
    except ImportError as exc:
        hint = missing_dependency_message(exc)
        if debug or hint is None:
            if debug:
                raise
            print(f"{prog}: error: {type(exc).__name__}: {_one_line(exc)} (rerun with --debug or {DEBUG_ENV}=1 "
                  "for the traceback)", file=sys.stderr)
            return 1
        print(f"{prog}: error: {hint}", file=sys.stderr)
        return 2
    except CLEAR_ERRORS as exc:
        if debug:
            raise
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - the top-level catch of a command-line tool
        if debug:
            raise
        print(f"{prog}: error: unexpected {type(exc).__name__}: {_one_line(exc)} (rerun with --debug or "
              f"{DEBUG_ENV}=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
