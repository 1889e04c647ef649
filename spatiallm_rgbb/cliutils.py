"""Shared command-line conventions for every ``spatiallm-rgbb`` command (stdlib only, imports nothing heavy).

* one flag style: SpatialLM's snake_case (``--pred_dir``); the kebab-case spelling of every long flag
  (``--pred-dir``) still parses as a hidden alias (not shown in ``--help``);
* :class:`HelpFormatter`: argparse's ``ArgumentDefaultsHelpFormatter`` (every default shown) keeping the
  description's line breaks;
* help without reST markup (``:func:`x``` / ````x```` -> ``x``);
* :func:`convention_problems` lists what breaks these rules (a flag without help, ...), for the tests;
* :func:`require` imports an optional dependency or raises :class:`MissingDependency` naming the
  extra that installs it (``pip install spatiallm-rgbb[io]``).

Command modules build their parsers as usual; :func:`apply_conventions` (run by ``cli.build_parser``
on every subcommand) does the rest.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import re
import sys
import warnings
from types import ModuleType
from typing import Dict, Iterator, List, Optional

__all__ = [
    "EXTRAS",
    "HelpFormatter",
    "MissingDependency",
    "apply_conventions",
    "convention_problems",
    "require",
    "strip_markup",
    "warnings_as_lines",
]

#: Optional dependency (import name) -> the extra of ``spatiallm-rgbb`` that installs it.
EXTRAS: Dict[str, str] = {
    "open3d": "io",
    "rerun": "viz",
    "pyarrow": "viz",
    "tensorboard": "tensorboard",
}

_ROLE = re.compile(r":[a-zA-Z:]+:`(~?)([^`]+)`")  # :func:`x`, :class:`~a.B` (-> B)
_LITERAL = re.compile(r"``([^`]+)``")


class MissingDependency(ImportError):
    """An optional dependency is not installed; the message names the pip extra that installs it."""


def require(module: str, feature: str, extra: Optional[str] = None) -> ModuleType:
    """Import an optional dependency, or raise :class:`MissingDependency` naming its extra.

    Args:
        module: import name (``"open3d"``, ``"rerun"``).
        feature: what needs it, for the message (``"reading PLY files"``).
        extra: the pip extra; default ``EXTRAS[top-level module]``.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        name = extra or EXTRAS.get(top, top)
        raise MissingDependency(
            f"{feature} needs the optional dependency {top!r}, which is not installed ({exc}); "
            f"install it with: pip install spatiallm-rgbb[{name}]"
        ) from exc


def missing_dependency_message(exc: ImportError) -> Optional[str]:
    """A one-line install hint for an ImportError of a known optional dependency, else None."""
    if isinstance(exc, MissingDependency):
        return str(exc)
    name = (getattr(exc, "name", None) or "").split(".")[0]
    if name in EXTRAS:
        return (f"the optional dependency {name!r} is not installed ({exc}); "
                f"install it with: pip install spatiallm-rgbb[{EXTRAS[name]}]")
    return None


def strip_markup(text: Optional[str]) -> Optional[str]:
    """Help text without reST roles and literals: ``:func:`x``` and ````x```` become ``x``."""
    if not text or text is argparse.SUPPRESS:
        return text
    text = _ROLE.sub(lambda m: m.group(2).split(".")[-1] if m.group(1) else m.group(2), text)
    return _LITERAL.sub(r"\1", text)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown after every flag's help (not for on/off switches and empty defaults); the
    description keeps its own line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text:
            return text
        return super()._get_help_string(action)


def _snake(flag: str) -> str:
    return "--" + flag[2:].replace("-", "_")


def _kebab(flag: str) -> str:
    return "--" + flag[2:].replace("_", "-")


def _subparsers(parser: argparse.ArgumentParser) -> List[argparse.ArgumentParser]:
    out: List[argparse.ArgumentParser] = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            seen = set()
            for sub in action.choices.values():
                if id(sub) not in seen:
                    seen.add(id(sub))
                    out.append(sub)
    return out


def apply_conventions(parser: argparse.ArgumentParser, recursive: bool = True) -> argparse.ArgumentParser:
    """Bring a parser (and its subcommands) to the project's conventions, in place; returns it.

    Every long flag is shown in snake_case; its kebab-case spelling (and the old spelling, when the
    module wrote it in kebab-case) parses too, hidden. The formatter becomes :class:`HelpFormatter`,
    reST markup is removed from the description and every help text. Flags keep their ``dest``.
    """
    parser.formatter_class = HelpFormatter
    parser.description = strip_markup(parser.description)
    parser.epilog = strip_markup(parser.epilog)
    table = parser._option_string_actions
    for action in parser._actions:
        action.help = strip_markup(action.help)
        if not action.option_strings:
            continue
        shown: List[str] = []
        for flag in action.option_strings:
            if not flag.startswith("--"):
                shown.append(flag)
                continue
            snake, kebab = _snake(flag), _kebab(flag)
            for alias in (snake, kebab):
                if table.get(alias, action) is action:
                    table[alias] = action
            canonical = snake if table.get(snake) is action else flag
            if canonical not in shown:
                shown.append(canonical)
        action.option_strings = shown
    if recursive:
        for sub in _subparsers(parser):
            apply_conventions(sub)
    return parser


def convention_problems(parser: argparse.ArgumentParser, where: str = "") -> List[str]:
    """What in a parser (and its subcommands) breaks the conventions: a flag without help text, a
    shown kebab-case flag, reST markup left in a help text. Empty when all is well."""
    where = where or parser.prog
    problems: List[str] = []
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)):
            continue
        name = "/".join(action.option_strings) or action.dest
        if action.help is argparse.SUPPRESS:
            continue
        if not action.help or not str(action.help).strip():
            problems.append(f"{where}: {name} has no help text")
        elif strip_markup(action.help) != action.help:
            problems.append(f"{where}: {name}: reST markup in its help: {action.help!r}")
        for flag in action.option_strings:
            if flag.startswith("--") and "-" in flag[2:]:
                problems.append(f"{where}: {flag} is shown in kebab-case (expected {_snake(flag)})")
    for sub in _subparsers(parser):
        problems.extend(convention_problems(sub))
    return problems


def write_line(text: str) -> None:
    """One line to stderr without breaking a running tqdm progress bar (``tqdm.write`` when tqdm is there)."""
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency; stay usable without it
        print(text, file=sys.stderr)
        return
    tqdm.write(text, file=sys.stderr)


@contextlib.contextmanager
def warnings_as_lines(prefix: str = "warning: ") -> Iterator[None]:
    """Within the block, every Python warning is shown as one line ``warning: <message>`` on stderr through
    :func:`write_line` (so it never breaks a progress bar), instead of the file:line + source-line format."""
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        write_line(prefix + " ".join(str(message).split()))

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous
