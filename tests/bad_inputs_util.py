"""Shared helpers for the bad-input tables (``tests/test_bad_inputs*.py``).

Importable from any test (pytest puts ``tests/`` on ``sys.path``)::

    from bad_inputs_util import assert_raises_naming, assert_command_error, run_command

API rows (a Python call with a bad argument)::

    assert_raises_naming(ValueError, fn, "alpha", "finite", args=(...), kwargs={...})
        -> the exception; asserts its type (isinstance) AND that every given name occurs in str(exc)
           (case-sensitive), and that the message is not empty.

Command rows (``spatiallm-rgbb <argv>``)::

    run_command(argv, subprocess=False, cwd=None, env=None, timeout=300, main=None) -> CommandResult(code, stdout, stderr)
        in-process through ``spatiallm_rgbb.cli.main`` (or ``main``, any ``main(argv) -> int`` such as
        ``spatiallm_rgbb.synth.__main__.main``) (fast; SystemExit from argparse becomes the code; an
        exception escaping ``main`` is caught and its traceback put in ``stderr`` with code 1, so the row
        fails clearly), or ``subprocess=True``: the console entry point ``spatiallm_rgbb.cli:main`` in a fresh
        interpreter (``main`` is ignored then).
    assert_command_error(argv, *names, subprocess=False, code=2, cwd=None, main=None) -> CommandResult
        asserts exit code ``code`` (2), exactly one stderr line containing ``error:``, every name in that
        line, and no ``Traceback`` in stdout or stderr.

Row ids: ``rows(dict_of_id_to_case)`` -> list of ``pytest.param(case, id=key)`` for ``parametrize``.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess as _subprocess
import sys
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Optional, Sequence

import pytest


@dataclass
class CommandResult:
    """Exit code and captured text of one command run."""

    code: int
    stdout: str
    stderr: str

    def error_lines(self) -> list[str]:
        """The stderr lines containing ``error:``."""
        return [line for line in self.stderr.splitlines() if "error:" in line]


def run_command(
    argv: Sequence[str],
    subprocess: bool = False,
    cwd: Optional[str] = None,
    env: Optional[Mapping[str, str]] = None,
    timeout: float = 300,
    main: Optional[Callable[[list], Any]] = None,
) -> CommandResult:
    """Run ``spatiallm-rgbb *argv`` in-process (default) or in a subprocess; see the module docstring."""
    argv = [str(a) for a in argv]
    if subprocess:
        full_env = dict(os.environ)
        full_env.setdefault("OMP_NUM_THREADS", "1")
        full_env.update(env or {})
        proc = _subprocess.run(
            [sys.executable, "-c", "import sys; from spatiallm_rgbb.cli import main; sys.exit(main())", *argv],
            capture_output=True, text=True, cwd=cwd, env=full_env, timeout=timeout,
        )
        return CommandResult(proc.returncode, proc.stdout, proc.stderr)
    if main is None:
        from spatiallm_rgbb.cli import main

    out, err = io.StringIO(), io.StringIO()
    old_cwd = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except BaseException:  # noqa: BLE001 - a row must report an escaping exception, not crash
                err.write(traceback.format_exc())
                code = 1
    finally:
        os.chdir(old_cwd)
    return CommandResult(int(code or 0), out.getvalue(), err.getvalue())


def assert_command_error(
    argv: Sequence[str],
    *names: str,
    subprocess: bool = False,
    code: int = 2,
    cwd: Optional[str] = None,
    env: Optional[Mapping[str, str]] = None,
    main: Optional[Callable[[list], Any]] = None,
) -> CommandResult:
    """Run the command and assert the bad-input contract (exit ``code``, one ``error:`` line naming
    every ``names`` entry, no traceback). Returns the :class:`CommandResult` for further checks."""
    res = run_command(argv, subprocess=subprocess, cwd=cwd, env=env, main=main)
    shown = f"argv={list(argv)}\n--- stdout ---\n{res.stdout[-3000:]}\n--- stderr ---\n{res.stderr[-3000:]}"
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout, f"traceback printed\n{shown}"
    assert res.code == code, f"exit code {res.code}, expected {code}\n{shown}"
    lines = res.error_lines()
    assert len(lines) == 1, f"expected exactly one 'error:' line on stderr, got {len(lines)}\n{shown}"
    for name in names:
        assert str(name) in lines[0], f"error line does not name {name!r}: {lines[0]!r}\n{shown}"
    return res


def assert_raises_naming(
    exc_type: type[BaseException] | tuple[type[BaseException], ...],
    fn: Callable[..., Any],
    *names: str,
    args: Sequence[Any] = (),
    kwargs: Optional[Mapping[str, Any]] = None,
) -> BaseException:
    """Call ``fn(*args, **kwargs)``; assert it raises ``exc_type`` whose message names every ``names``."""
    with pytest.raises(exc_type) as info:
        fn(*args, **(kwargs or {}))
    message = str(info.value)
    assert message.strip(), f"{type(info.value).__name__} with an empty message"
    for name in names:
        assert str(name) in message, f"message does not name {name!r}: {message!r}"
    return info.value


def rows(cases: Mapping[str, Any]) -> list:
    """``{id: case}`` -> ``[pytest.param(case, id=id), ...]`` for ``pytest.mark.parametrize``."""
    return [pytest.param(case, id=key) for key, case in cases.items()]
