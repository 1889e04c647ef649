"""Mutation testing of the core modules: one small deliberate bug at a time, run against the tests that should notice.

A mutant is one AST edit of one module (an arithmetic or comparison operator swapped, a constant nudged, ``and`` /
``or`` swapped, a ``not`` or a unary minus dropped, a reduction or activation renamed: ``mean`` -> ``sum``,
``softmax`` -> ``log_softmax``, ...). Each mutant runs the module's targeted test files with ``pytest -x -q``; it is
*killed* when a test fails (or errors, or times out) and *survives* when every test passes. The score is
killed / (killed + survived).

Speed: the parent process imports the heavy third-party libraries (torch, transformers, numpy, scipy, shapely,
pytest) once and never imports the project; each mutant runs in a forked child whose import of the mutated module
is served from the mutated source by a ``sys.meta_path`` finder (the files on disk are never edited, so this is
safe beside other work in the same tree). Strings, docstrings, f-strings, ``raise`` statements (error messages)
and ``__repr__``-style text are not mutated.

Usage (from the repository root; one core, low priority):

    OMP_NUM_THREADS=1 nice -n 10 python tests/mutation/run_mutation.py                 # every module
    python tests/mutation/run_mutation.py --modules method codes --list                # list mutants, run nothing
    python tests/mutation/run_mutation.py --modules method --only 12 40                # some mutants by index
    python tests/mutation/run_mutation.py --json out.json                              # machine-readable result

Survivors are printed as ``module:line  original -> mutant`` with the mutant's index; each must either be killed
by a new test or be explained as equivalent (``tests/mutation/equivalent.md``; ``--explained`` reads that list and
reports which survivors it does not cover).
"""

from __future__ import annotations

import argparse
import ast
import copy
import importlib.abc
import importlib.util
import json
import os
import re
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

ROOT = Path(__file__).resolve().parents[2]
TESTS = ROOT / "tests"

# module name -> (file, test files run for its mutants, fastest / most telling first)
METHOD_TESTS = ["tests/test_method_known_answers.py", "tests/test_hooks_known_answers.py", "tests/test_shift_and_loss.py"]
HOOK_TESTS = ["tests/test_hooks_known_answers.py", "tests/test_feature_hook.py", "tests/test_shift_and_loss.py",
              "tests/test_wrap.py", "tests/test_prototype_passes.py", "tests/test_registry_and_swap.py"]
IO_TESTS = ["tests/test_adapter_io.py", "tests/test_adapter_fixture.py", "tests/test_bad_inputs_api.py"]
EVAL_TESTS = ["tests/test_eval_iou.py", "tests/test_eval_thresholds.py", "tests/test_eval_metrics.py"]
MODULES: Dict[str, Tuple[str, List[str]]] = {
    "method": ("spatiallm_rgbb/method.py", METHOD_TESTS),
    "codes": ("spatiallm_rgbb/codes.py", ["tests/test_method_known_answers.py", "tests/test_feature_hook.py"]),
    "hooks.feature": ("hooks/feature.py", HOOK_TESTS),
    "hooks.shift": ("hooks/shift.py", HOOK_TESTS),
    "hooks.loss": ("hooks/loss.py", HOOK_TESTS + ["tests/test_bad_inputs_api.py"]),
    "adapter_io": ("spatiallm_rgbb/adapter_io.py", IO_TESTS),
    "plugin_state": ("spatiallm_rgbb/plugin_state.py", IO_TESTS),
    "eval.iou": ("spatiallm_rgbb/eval/iou.py", EVAL_TESTS),
    "eval.matching": ("spatiallm_rgbb/eval/matching.py", EVAL_TESTS),
    "eval.metrics": ("spatiallm_rgbb/eval/metrics.py", EVAL_TESTS),
    "data.oracle": ("spatiallm_rgbb/data/oracle.py", ["tests/test_oracle_known_answers.py", "tests/test_data_oracle.py"]),
}
PACKAGE_OF_DIR = {"spatiallm_rgbb": "spatiallm_rgbb", "hooks": "spatiallm_rgbb.hooks", "adapters": "spatiallm_rgbb.adapters"}

BINOP_SWAPS = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.FloorDiv: ast.Div,
               ast.Pow: ast.Mult, ast.Mod: ast.FloorDiv}
CMP_SWAPS = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq,
             ast.NotEq: ast.Eq, ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In}
NAME_SWAPS = {"mean": "sum", "sum": "mean", "max": "min", "min": "max", "argmax": "argmin", "argmin": "argmax",
              "any": "all", "all": "any", "softplus": "relu", "softmax": "log_softmax", "log_softmax": "softmax",
              "xlogy": "mul", "zeros": "ones", "zeros_like": "ones_like", "new_zeros": "new_ones",
              "clamp_min": "clamp_max", "norm": "sum", "abs": "neg", "isfinite": "isnan", "intersection": "union",
              "union": "intersection", "index_add": "index_copy", "maximum": "minimum", "minimum": "maximum"}
MUTATED_BUILTINS = {"min": "max", "max": "min", "abs": "float", "any": "all", "all": "any", "sum": "max"}
SKIP_FUNCTIONS = {"__repr__", "extra_repr", "_model_card", "__str__"}


@dataclass
class Mutant:
    module: str
    index: int
    line: int
    kind: str
    before: str
    after: str
    source: str = field(repr=False, default="")
    original: str = field(repr=False, default="")  # the file's text the mutant was made from
    status: str = ""
    seconds: float = 0.0
    detail: str = ""

    @property
    def key(self) -> str:
        return f"{self.module}:{self.line} {self.kind}: {self.before} -> {self.after}"


# ------------------------------------------------------------------------------------------------ the mutator
class _Sites(ast.NodeVisitor):
    """Collect (node id path, kind, replacement maker) for every mutable site outside strings and raises."""

    def __init__(self, int_constants: bool = False) -> None:
        self.sites: List[Tuple[ast.AST, str, object]] = []
        self._skip = 0
        self.int_constants = int_constants  # off-by-one integers (indices, dims, shapes): mostly crashes, off by default

    def _skipping(self, node: ast.AST) -> None:
        self._skip += 1
        self.generic_visit(node)
        self._skip -= 1

    def visit_Raise(self, node):  # error messages and their arguments
        self._skipping(node)

    def visit_JoinedStr(self, node):
        self._skipping(node)

    def visit_Assert(self, node):
        self._skipping(node)

    def visit_FunctionDef(self, node):
        if node.name in SKIP_FUNCTIONS:
            return self._skipping(node)
        self.generic_visit(node)

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_Expr(self, node):  # docstrings and bare calls: only the call's arguments
        if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            return
        self.generic_visit(node)

    def visit_Call(self, node):
        if isinstance(node.func, ast.Name) and node.func.id in ("warn", "print", "log", "ValueError", "TypeError"):
            return self._skipping(node)
        if isinstance(node.func, ast.Attribute) and node.func.attr in ("warn", "debug", "info", "warning", "format"):
            return self._skipping(node)
        if not self._skip:
            if isinstance(node.func, ast.Attribute) and node.func.attr in NAME_SWAPS:
                self.sites.append((node.func, "call", NAME_SWAPS[node.func.attr]))
            elif isinstance(node.func, ast.Name) and node.func.id in MUTATED_BUILTINS:
                self.sites.append((node.func, "builtin", MUTATED_BUILTINS[node.func.id]))
        self.generic_visit(node)

    def visit_BinOp(self, node):
        textual = (ast.JoinedStr, ast.List, ast.Tuple, ast.ListComp)
        if any(isinstance(x, textual) or (isinstance(x, ast.Constant) and isinstance(x.value, str))
               for x in (node.left, node.right)):
            return self._skipping(node)  # string / list concatenation
        if not self._skip and type(node.op) in BINOP_SWAPS:
            self.sites.append((node, "binop", BINOP_SWAPS[type(node.op)]))
        self.generic_visit(node)

    def visit_AugAssign(self, node):
        if not self._skip and type(node.op) in BINOP_SWAPS:
            self.sites.append((node, "augassign", BINOP_SWAPS[type(node.op)]))
        self.generic_visit(node)

    def visit_Compare(self, node):
        if not self._skip:
            for i, op in enumerate(node.ops):
                if type(op) in CMP_SWAPS:
                    self.sites.append((node, f"compare{i}", CMP_SWAPS[type(op)]))
        self.generic_visit(node)

    def visit_BoolOp(self, node):
        if not self._skip:
            self.sites.append((node, "boolop", ast.Or if isinstance(node.op, ast.And) else ast.And))
        self.generic_visit(node)

    def visit_UnaryOp(self, node):
        if isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant):
            return  # a negative literal (an index such as -1, IGNORE_INDEX): a constant, see visit_Constant
        if not self._skip and isinstance(node.op, (ast.Not, ast.USub)):
            self.sites.append((node, "unary", None))
        self.generic_visit(node)

    def visit_Constant(self, node):
        if self._skip or isinstance(node.value, str) or node.value is None or isinstance(node.value, bytes):
            return
        if isinstance(node.value, bool):
            self.sites.append((node, "constant", not node.value))
        elif isinstance(node.value, int) and self.int_constants:
            self.sites.append((node, "int", node.value + 1))
        elif isinstance(node.value, float):
            self.sites.append((node, "constant", node.value * 2 if node.value else 1.0))


def _skip_module_level(tree: ast.Module) -> List[ast.AST]:
    """Top-level statements whose sites are not mutated: imports, ``__all__``, the docstring."""
    out = []
    for stmt in tree.body:
        if isinstance(stmt, (ast.Import, ast.ImportFrom)):
            out.append(stmt)
        elif isinstance(stmt, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in stmt.targets):
            out.append(stmt)
    return out


def _apply(tree: ast.Module, target_index: int, sites_of) -> Tuple[ast.Module, str, str]:
    """A deep copy of ``tree`` with site ``target_index`` mutated; (tree, before text, after text)."""
    new = copy.deepcopy(tree)
    node, kind, repl = sites_of(new)[target_index]
    before = ast.unparse(node) if not isinstance(node, ast.Attribute) else node.attr
    if kind == "binop" or kind == "augassign":
        node.op = repl()
    elif kind.startswith("compare"):
        i = int(kind[len("compare"):])
        node.ops[i] = repl()
    elif kind == "boolop":
        node.op = repl()
    elif kind == "unary":
        parent = _parent_map(new)[node]
        _replace_child(parent, node, node.operand)
        return new, before, ast.unparse(node.operand)
    elif kind in ("constant", "int"):
        node.value = repl
    elif kind == "call":
        node.attr = repl
        return new, before, repl
    elif kind == "builtin":
        before = node.id
        node.id = repl
        return new, before, repl
    return new, before, ast.unparse(node)


def _parent_map(tree: ast.AST) -> Dict[ast.AST, ast.AST]:
    return {child: parent for parent in ast.walk(tree) for child in ast.iter_child_nodes(parent)}


def _replace_child(parent: ast.AST, old: ast.AST, new: ast.AST) -> None:
    for name, value in ast.iter_fields(parent):
        if value is old:
            setattr(parent, name, new)
            return
        if isinstance(value, list):
            for i, item in enumerate(value):
                if item is old:
                    value[i] = new
                    return
    raise RuntimeError("child not found")


INT_CONSTANTS = False  # --int_constants


def _sites(tree: ast.Module) -> List[Tuple[ast.AST, str, object]]:
    skip = set(map(id, _skip_module_level(tree)))
    visitor = _Sites(INT_CONSTANTS)
    for stmt in tree.body:
        if id(stmt) not in skip:
            visitor.visit(stmt)
    return visitor.sites


def mutants_of(module: str) -> List[Mutant]:
    path = ROOT / MODULES[module][0]
    text = path.read_text()
    tree = ast.parse(text)
    out = []
    for i, (node, kind, _) in enumerate(_sites(tree)):
        new, before, after = _apply(tree, i, _sites)
        source = ast.unparse(ast.fix_missing_locations(new))
        out.append(Mutant(module, i, getattr(node, "lineno", 0), kind, _short(before), _short(after), source, text))
    return out


def _short(text: str, width: int = 70) -> str:
    text = " ".join(text.split())
    return text if len(text) <= width else text[: width - 3] + "..."


def import_name(module: str) -> str:
    rel = Path(MODULES[module][0])
    return ".".join([PACKAGE_OF_DIR[rel.parts[0]], *rel.with_suffix("").parts[1:]])


# ------------------------------------------------------------------------------------------------ running
class _MutantFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Serves one module from a mutated source (its own file name, so tracebacks point at the real file)."""

    def __init__(self, name: str, path: Path, source: str) -> None:
        self.name, self.path, self.source = name, path, source

    def find_spec(self, fullname, path=None, target=None):
        if fullname != self.name:
            return None
        return importlib.util.spec_from_file_location(fullname, str(self.path), loader=self)

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        exec(compile(self.source, str(self.path), "exec"), module.__dict__)


def _child(mutant: Optional[Mutant], tests: Sequence[str], quiet: bool) -> None:
    """In the forked child: install the finder, run pytest, exit with its code."""
    import pytest

    if mutant is not None:
        sys.meta_path.insert(0, _MutantFinder(import_name(mutant.module), ROOT / MODULES[mutant.module][0], mutant.source))
    if quiet:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
    args = ["-x", "-q", "-m", "not slow", "-p", "no:cacheprovider", "--no-header", "-W", "ignore"]
    for test_file in tests:  # one file after the other: a mutant killed by the first never collects the others
        code = int(pytest.main([*args, test_file]))
        if code != 0:
            os._exit(code)
    os._exit(0)


def run_one(mutant: Optional[Mutant], tests: Sequence[str], timeout: float, quiet: bool = True) -> Tuple[str, float]:
    start = time.monotonic()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            _child(mutant, tests, quiet)
        finally:
            os._exit(99)
    deadline = start + timeout
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return "killed (timeout)", time.monotonic() - start
        time.sleep(0.05)
    code = os.waitstatus_to_exitcode(status)
    elapsed = time.monotonic() - start
    if code == 0:
        return "survived", elapsed
    if code == 5:  # pytest: no tests collected
        return "error (no tests)", elapsed
    return "killed", elapsed


def _preimport() -> None:
    """The heavy third-party imports, once, in the parent (never the project)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    import numpy  # noqa: F401
    import pytest  # noqa: F401
    import scipy.optimize  # noqa: F401
    import shapely.geometry  # noqa: F401
    import torch

    torch.set_num_threads(1)
    import safetensors.torch  # noqa: F401
    import transformers  # noqa: F401
    from transformers import PreTrainedModel, PreTrainedTokenizerFast, Trainer  # noqa: F401
    from transformers.models.qwen2 import modeling_qwen2  # noqa: F401

    try:
        import hypothesis  # noqa: F401
    except ImportError:
        pass
    loaded = [m for m in sys.modules if m == "spatiallm_rgbb" or m.startswith("spatiallm_rgbb.")]
    if loaded:
        raise RuntimeError(f"the parent imported the project ({loaded[:3]}); mutants would not be used")


def read_explained(path: Path) -> Dict[str, str]:
    """``tests/mutation/equivalent.md`` rows ``| module:line kind: before -> after | why |`` by key."""
    out = {}
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        m = re.match(r"^\|\s*`(.+?)`\s*\|\s*(.+?)\s*\|\s*$", line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--modules", nargs="*", default=list(MODULES), choices=list(MODULES), help="modules to mutate")
    parser.add_argument("--only", nargs="*", type=int, default=None, help="mutant indices (with one module)")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--timeout", type=float, default=240.0, help="seconds per mutant (a timeout counts as killed)")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--explained", type=Path, default=Path(__file__).with_name("equivalent.md"),
                        help="survivors explained as equivalent (markdown table rows)")
    parser.add_argument("--verbose", action="store_true", help="show pytest's output")
    parser.add_argument("--no_baseline", action="store_true", help="skip the unmutated run of the targeted tests")
    parser.add_argument("--int_constants", action="store_true", help="also nudge integer constants (+1)")
    parser.add_argument("--sample", type=int, default=None,
                        help="at most this many mutants per module, a seeded choice (the score is then over the sample)")
    parser.add_argument("--seed", type=int, default=0, help="seed of --sample")
    parser.add_argument("--tests", nargs="*", default=None,
                        help="run these test files instead of the modules' targeted ones (to check a survivor elsewhere)")
    args = parser.parse_args(argv)
    os.chdir(ROOT)
    global INT_CONSTANTS
    INT_CONSTANTS = args.int_constants
    if args.tests:
        for module in args.modules:
            MODULES[module] = (MODULES[module][0], list(args.tests))

    plan: List[Mutant] = []
    for module in args.modules:
        mutants = mutants_of(module)
        if args.only is not None:
            mutants = [m for m in mutants if m.index in set(args.only)]
        if args.sample is not None and len(mutants) > args.sample:
            import random

            chosen = sorted(random.Random(f"{args.seed}:{module}").sample(range(len(mutants)), args.sample))
            mutants = [mutants[i] for i in chosen]
        plan += mutants
    if args.list:
        for m in plan:
            print(f"{m.index:4d} {m.key}")
        print(f"{len(plan)} mutants")
        return 0

    _preimport()
    started = time.monotonic()
    baseline: Dict[str, float] = {}
    for module in ([] if args.no_baseline else args.modules):  # the unmutated code must pass its targeted tests
        status, seconds = run_one(None, MODULES[module][1], args.timeout * 2, quiet=not args.verbose)
        if status != "survived":
            print(f"baseline: the targeted tests of {module} fail without a mutant ({status}); fix them first")
            return 2
        baseline[module] = seconds
        print(f"baseline {module}: pass in {seconds:.1f} s", flush=True)
    for n, m in enumerate(plan, 1):
        if (ROOT / MODULES[m.module][0]).read_text() != m.original:  # edited during the run: not a fair mutant
            m.status = "error (stale)"
            print(f"[{n}/{len(plan)}] {m.status}: {m.module} changed on disk during the run; rerun it", flush=True)
            continue
        m.status, m.seconds = run_one(m, MODULES[m.module][1], args.timeout, quiet=not args.verbose)
        print(f"[{n}/{len(plan)}] {m.status:16s} {m.seconds:6.1f} s  {m.index:4d} {m.key}", flush=True)

    explained = read_explained(args.explained)
    killed = [m for m in plan if m.status.startswith("killed")]
    survived = [m for m in plan if m.status == "survived"]
    errors = [m for m in plan if m.status.startswith("error")]
    total = len(killed) + len(survived)
    score = len(killed) / total if total else float("nan")
    print(f"\nmutation score {len(killed)}/{total} = {score:.1%} ({len(errors)} errors) in "
          f"{time.monotonic() - started:.0f} s")
    per_module = {}
    for module in args.modules:
        k = sum(1 for m in killed if m.module == module)
        s = sum(1 for m in survived if m.module == module)
        per_module[module] = {"killed": k, "survived": s}
        print(f"  {module:14s} {k:4d} killed {s:3d} survived")
    unexplained = [m for m in survived if m.key not in explained]
    if survived:
        print("\nsurvivors:")
        for m in survived:
            why = explained.get(m.key)
            print(f"  {m.index:4d} {m.key}" + (f"   [equivalent: {why}]" if why else "   [UNEXPLAINED]"))
    if args.json:
        args.json.write_text(json.dumps({
            "score": score, "killed": len(killed), "survived": len(survived), "errors": len(errors),
            "per_module": per_module, "baseline_s": baseline,
            "survivors": [{"index": m.index, "key": m.key, "explained": explained.get(m.key)} for m in survived],
            "mutants": [{"index": m.index, "key": m.key, "status": m.status, "seconds": round(m.seconds, 2)} for m in plan],
        }, indent=1))
    return 0 if not unexplained else 1


if __name__ == "__main__":
    sys.exit(main())
