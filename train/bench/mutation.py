"""`cf-bench mutation`: mutation testing of the safety core; every surviving mutant listed.

    cf-bench mutation [--module NAME ...] [--max-mutants N] [--jobs N] [--timeout-s S] [--json FILE] [--list]

A mutant is one small change at one place of a safety module (the operators below). Each
module's own tests (``MODULES``) run against each of its mutants; a mutant that no test
fails on *survives*: either a test is missing, or the change does not change behaviour (an
equivalent mutant). The equivalent ones are listed in ``EQUIVALENT``, each with its reason
(docs/testing.md); the benchmark reports the others as unexplained.

How: the source files are never changed. This process imports the third-party libraries
once; for each mutant it forks, and the child loads the mutated module (its AST, compiled
in memory under the real file name) in place of the real one through an import hook, runs
``pytest -x`` on those of the module's tests that run the mutated line (found by one run
under coverage with per-test contexts) in a scratch folder (Hypothesis writes its examples
there), and exits with pytest's status. A mutant on a line no test runs survives unrun
(``not_run``). A child that uses more than ``--timeout-s`` of CPU (a mutant
that loops) is killed and counts as killed. The tests of each module first run once with
no mutant: they must pass, and their CPU time sets the default timeout. Tests that start other
processes do not see the mutant (only this process is mutated).

Operators (mutmut's core set, without string mutations, which only change messages):
comparisons (``<`` <-> ``<=``, ``>`` <-> ``>=``, ``==`` <-> ``!=``, ``is`` <-> ``is not``,
``in`` <-> ``not in``), arithmetic (``+`` <-> ``-``, ``*`` <-> ``/``, ``//`` -> ``/``,
``%`` -> ``*``, ``**`` -> ``*``, also in ``+=`` and the like), ``a + b`` / ``a - b`` -> ``a``
(a dropped term), ``and`` <-> ``or``, ``not x`` -> ``x``, ``-x`` -> ``x``, number ``n`` ->
``n + 1``, ``True`` <-> ``False``, ``min`` <-> ``max``, inside functions and methods.
Module and class level (constants, dataclass defaults), annotations, docstrings and
f-strings are left alone.

It takes CPU: about one run of the module's tests per mutant (a killed mutant stops at its
first failing test). Run it with ``nice``; ``--module`` and ``--max-mutants`` make it small.
"""

from __future__ import annotations

import argparse
import ast
import importlib.abc
import importlib.util
import json
import math
import os
import resource
import signal
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
WALL_FACTOR = 20.0
"""A mutant's run may take this many times its CPU limit in wall time (a loaded machine)."""


@dataclass(frozen=True)
class Target:
    """One module of the safety core: its file, the part of it mutated, and its own tests."""

    module: str
    scope: tuple[str, ...]
    """Top-level functions or classes mutated (empty: the whole module)."""
    tests: tuple[str, ...]


MODULES = {
    "envelope": Target("runtime.safety.envelope", (), ("tests/runtime/safety/test_envelope.py",)),
    "supervisor": Target("runtime.safety.supervisor", (), ("tests/runtime/safety/test_supervisor.py",
                                                           "tests/runtime/safety/test_cruise.py",
                                                           "tests/runtime/safety/test_driver.py")),
    # the receiver: the checks of one message's frames (SecOC's among them), and the node's receive loop
    "can_receiver": Target("interfaces.can.codec", ("RxChecker", "RxCounts", "RxResult"),
                           ("tests/interfaces/can/test_codec.py", "tests/interfaces/can/test_source.py",
                            "tests/interfaces/can/test_secoc.py")),
    "can_endpoint": Target("interfaces.can.endpoint", ("CanEndpoint", "Received"),
                           ("tests/interfaces/can/test_source.py",)),
    "kinematics": Target("runtime.kinematics", (), ("tests/runtime/test_kinematics.py",)),
    "reward": Target("runtime.scoring.reward", (), ("tests/runtime/scoring/test_reward.py",)),
}
"""What ``--module`` names; each mutant of a module runs its tests here."""

EQUIVALENT: dict[str, str] = {
    "supervisor _float32: return F32(x) if not abs(x) >= _FLOAT32_OVERFLOW else F32(math.copysign(math.inf, x)) "
    ":: `>=` -> `>` (1)":
        "at exactly 2^128 - 2^103 the float32 cast rounds to inf as well; the branch only spares numpy's "
        "overflow warning",
    "supervisor Supervisor.__init__: self._envelope = Envelope(config.envelope, 1, dt_s) if config.envelope.enabled "
    "else None :: `1` -> `2`":
        "__init__ ends with reset(), which sizes the envelope for one car again (Envelope.reset(1))",
    "supervisor Supervisor.__init__: self._cruise = Cruise(cruise, 1, dt_s) if cruise is not None else None "
    ":: `1` -> `2`":
        "__init__ ends with reset(), which sizes the cruise for one car again (Cruise.reset(1))",
    "supervisor Supervisor.reset: self._last_lead_valid = True :: `True` -> `False`":
        "read only with a last valid observation; after reset there is none (every period is stale) until a "
        "fresh valid reading, which sets _last_lead_valid itself",
    "supervisor Supervisor.decide: elif self.driver is not None and self.driver.state == AccState.GAS_OVERRIDE "
    "and accel < 0.0: :: `<` -> `<=` (1)":
        "at a command of exactly 0 the override sets 0 again (the sign of a zero at most)",
    "supervisor Supervisor.reset: self._periods_without_valid = 0 :: `0` -> `1`":
        "read only while a last valid observation exists, and set to 0 whenever one is stored; after reset "
        "there is none, so the input is stale either way",
    "supervisor Supervisor.stopping_distance_violated: if v_l < 0.0: :: `<` -> `<=` (1)":
        "a leader speed of exactly 0 is set to 0",
    "supervisor Supervisor._ramp: if F32(prev) <= target: :: `<=` -> `<` (1)":
        "at prev == target the ramp's max(target, prev - jerk * dt) is target, i.e. prev again",
    "reward time_to_collision_s: ttc = np.where(closing_mps > 0.0, spacing_m / np.where(closing_mps > 0.0, "
    "closing_mps, 1.0), np.inf) :: `>` -> `>=` (1) #2":
        "the inner guard only keeps the division finite; where closing is 0 the outer np.where takes inf anyway",
    "reward time_to_collision_s: ttc = np.where(closing_mps > 0.0, spacing_m / np.where(closing_mps > 0.0, "
    "closing_mps, 1.0), np.inf) :: `1.0` -> `2.0`":
        "the divisor put where nothing closes is never used: the outer np.where takes inf there",
    "reward time_headway_s: return np.where(moving, spacing_m / np.where(moving, speed, 1.0), np.inf) :: `1.0` -> `2.0`":
        "the divisor put where the follower stands is never used: the outer np.where takes inf there",
    "reward f_ttc: danger = ttc <= threshold_s  # NaN compares False: no penalty from undefined TTC :: `<=` -> `<` (1)":
        "at TTC exactly the threshold the feature is log(1) = 0 either way",
    "reward f_headway: log_h = np.log(np.where(valid, h, 1.0)) :: `1.0` -> `2.0`":
        "the stand-in for an invalid headway is never used: the result is np.where(valid, ..., 0.0)",
    "reward RewardConfig.to_json: return write_json_atomic(path, self.to_dict(), indent=2) :: `2` -> `3`":
        "only the JSON file's indentation; from_json reads the same values",
    "can_receiver RxChecker.__init__: self._period = 0 :: `0` -> `1`":
        "only _period - _last_trusted_period is read, and the first trusted frame sets _last_trusted_period to "
        "_period: the offset cancels",
    "can_receiver RxChecker.__init__: self._last_trusted_period = 0 :: `0` -> `1`":
        "never read before the first trusted frame sets it (with no counter yet, the check trusts the frame "
        "before reading `since`)",
    "can_receiver RxChecker.__init__: self._ahead = 0  # frames refused as two senders' since the last trusted "
    "one :: `0` -> `1`":
        "read only after a trusted frame, which sets it to 0 (the two-senders rule needs this period's counter, "
        "which only a trusted or repeated frame gives)",
    "can_receiver RxChecker.__init__: self._between = 0  # frames of this id since the last trusted one that the "
    "sender did send (crc, dlc, aged, ...) :: `0` -> `1`":
        "read only for a counter jump after a trusted frame, which sets it to 0",
    "envelope envelope_params: history_periods=config.history_periods(dt_s), has_delay=d > 0.0, :: `>` -> `>=` (1)":
        "with no delay (d = 0) there is no pipeline (k = 0, R = -inf): the pipeline's step then travels 0 m and "
        "ends at v, a1 >= -inf always picks a1, and the plan's x1 + x2 is x2: the same bits",
    "envelope _Ops.__init__: self.zero, self.one, self.inf = dtype(0.0), dtype(1.0), dtype(math.inf) :: "
    "`1.0` -> `2.0`":
        "`one` is only the stand-in divisor where the other branch of a where is taken (a moving car's stop "
        "distance, a stop within no room): never in a result",
    "envelope _array_ops: return _Ops(np.where, lambda a, b: np.where(b > a, b, a), lambda a, b: np.where(b < a, b, "
    "a), np.sqrt, dtype) :: `>` -> `>=` (1)":
        "differs from the builtin max only where the two values are equal, in the sign of a zero: at most a -0 "
        "command for a +0 one (the same acceleration, the same CAN frame); reasons compare values, where -0 == +0",
    "envelope _array_ops: return _Ops(np.where, lambda a, b: np.where(b > a, b, a), lambda a, b: np.where(b < a, b, "
    "a), np.sqrt, dtype) :: `<` -> `<=` (1)":
        "differs from the builtin min only where the two values are equal, in the sign of a zero: at most a -0 "
        "command for a +0 one (the same acceleration, the same CAN frame); reasons compare values, where -0 == +0",
    "envelope _max_accel_then_brake: room = ops.where(budget_m > ops.zero, budget_m, ops.one) :: `>` -> `>=` (1)":
        "room only keeps the stop-within division finite; at a budget of exactly 0 the result's own where takes "
        "-inf (or, at v = 0, keeps_moving), never that quotient",
}
"""Surviving mutants that change no behaviour, by :attr:`Mutant.key`, each with the reason
(docs/testing.md lists them). Every key must still name a mutant (tests/train/bench/test_mutation.py)."""

PRELOAD = ("numpy", "scipy", "pytest", "hypothesis", "can", "cantools", "onnxruntime")
"""Imported once before the first fork, so that a child starts its tests at once."""

_CMP = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq, ast.NotEq: ast.Eq,
        ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In}
_BIN = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.FloorDiv: ast.Div,
        ast.Mod: ast.Mult, ast.Pow: ast.Mult}
_SYM = {ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!=", ast.Is: "is",
        ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in", ast.Add: "+", ast.Sub: "-", ast.Mult: "*",
        ast.Div: "/", ast.FloorDiv: "//", ast.Mod: "%", ast.Pow: "**", ast.And: "and", ast.Or: "or"}


@dataclass(frozen=True)
class Mutant:
    """One change: its place and what it does."""

    target: str
    index: int
    """Its position among the module's mutation sites (the order of the AST walk)."""
    line: int
    where: str
    """The enclosing top-level function or class (and method)."""
    change: str
    code: str
    """The source line, stripped."""
    last_line: int
    """The last line of the mutated expression."""

    @property
    def key(self) -> str:
        """Names the mutant without its line number, so that edits elsewhere keep it."""
        return f"{self.target} {self.where}: {self.code} :: {self.change}"


class _Mutator(ast.NodeTransformer):
    """Walks a module in a fixed order; lists its mutation sites, or applies the one numbered ``apply``."""

    def __init__(self, scope: tuple[str, ...], apply: int | None = None) -> None:
        self.scope, self.apply = scope, apply
        self.sites: list[tuple[int, int, str, str]] = []  # (line, last line, where, change)
        self._where: list[str] = []
        self._in_function = 0

    def _site(self, node: ast.AST, change: str) -> bool:
        """Record a site; True when it is the one to apply."""
        if not self._in_function or (self.scope and self._where[0] not in self.scope):
            return False  # module and class level (constants, dataclass defaults) are left alone
        self.sites.append((node.lineno, node.end_lineno or node.lineno, ".".join(self._where), change))
        return len(self.sites) - 1 == self.apply

    def _named(self, node: Any) -> Any:
        self._where.append(node.name)
        function = not isinstance(node, ast.ClassDef)
        node.decorator_list = [self.visit(d) for d in node.decorator_list]
        if isinstance(node, ast.ClassDef):
            node.bases = [self.visit(b) for b in node.bases]
        else:
            node.args = self.visit(node.args)
        body = node.body
        if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                and isinstance(body[0].value.value, str):
            body = body[1:]  # the docstring
        self._in_function += function
        for stmt in body:
            self.visit(stmt)
        self._in_function -= function
        self._where.pop()
        return node

    visit_FunctionDef = visit_AsyncFunctionDef = visit_ClassDef = _named

    # left alone: annotations, docstrings and messages
    def visit_arg(self, node: ast.arg) -> ast.arg:
        return node

    def visit_AnnAssign(self, node: ast.AnnAssign) -> ast.AnnAssign:
        if node.value is not None:
            node.value = self.visit(node.value)
        return node

    def visit_JoinedStr(self, node: ast.JoinedStr) -> ast.JoinedStr:
        return node

    def visit_Expr(self, node: ast.Expr) -> ast.Expr:
        if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            return node  # an attribute's docstring
        self.generic_visit(node)
        return node

    def visit_Compare(self, node: ast.Compare) -> ast.Compare:
        self.generic_visit(node)
        for i, op in enumerate(node.ops):
            new = _CMP.get(type(op))
            if new and self._site(node, f"`{_SYM[type(op)]}` -> `{_SYM[new]}` ({i + 1})"):
                node.ops[i] = new()
        return node

    def visit_BinOp(self, node: ast.BinOp) -> ast.AST:
        self.generic_visit(node)
        new = _BIN.get(type(node.op))
        sym = _SYM.get(type(node.op), "?")
        if new and self._site(node, f"`{sym}` -> `{_SYM[new]}`"):
            node.op = new()
        if isinstance(node.op, (ast.Add, ast.Sub)) and self._site(node, f"`a {sym} b` -> `a`"):
            return node.left
        return node

    def visit_AugAssign(self, node: ast.AugAssign) -> ast.AugAssign:
        self.generic_visit(node)
        new = _BIN.get(type(node.op))
        if new and self._site(node, f"`{_SYM[type(node.op)]}=` -> `{_SYM[new]}=`"):
            node.op = new()
        return node

    def visit_BoolOp(self, node: ast.BoolOp) -> ast.BoolOp:
        self.generic_visit(node)
        new = ast.Or if isinstance(node.op, ast.And) else ast.And
        if self._site(node, f"`{_SYM[type(node.op)]}` -> `{_SYM[new]}`"):
            node.op = new()
        return node

    def visit_UnaryOp(self, node: ast.UnaryOp) -> ast.AST:
        self.generic_visit(node)
        if isinstance(node.op, ast.Not) and self._site(node, "`not x` -> `x`"):
            return node.operand
        if isinstance(node.op, ast.USub) and self._site(node, "`-x` -> `x`"):
            return node.operand
        return node

    def visit_Constant(self, node: ast.Constant) -> ast.Constant:
        v = node.value
        if isinstance(v, bool):
            if self._site(node, f"`{v}` -> `{not v}`"):
                return ast.copy_location(ast.Constant(not v), node)
        elif isinstance(v, (int, float)) and self._site(node, f"`{v!r}` -> `{v + 1!r}`"):
            return ast.copy_location(ast.Constant(v + 1), node)
        return node

    def visit_Name(self, node: ast.Name) -> ast.Name:
        swap = {"min": "max", "max": "min"}.get(node.id)
        if swap and isinstance(node.ctx, ast.Load) and self._site(node, f"`{node.id}` -> `{swap}`"):
            return ast.copy_location(ast.Name(swap, ast.Load()), node)
        return node


def source_path(module: str) -> Path:
    return REPO / Path(*module.split(".")).with_suffix(".py")


def mutants(name: str) -> list[Mutant]:
    """Every mutant of ``MODULES[name]``, in a fixed order."""
    target = MODULES[name]
    path = source_path(target.module)
    text = path.read_text()
    m = _Mutator(target.scope)
    m.visit(ast.parse(text, str(path)))
    lines, seen, out = text.splitlines(), {}, []
    for i, (line, last, where, change) in enumerate(m.sites):
        code = lines[line - 1].strip()
        n = seen[(where, code, change)] = seen.get((where, code, change), 0) + 1
        out.append(Mutant(name, i, line, where, change if n == 1 else f"{change} #{n}", code, last))
    return out


def mutated_code(name: str, index: int | None) -> Any:
    """The module's code object with mutant ``index`` applied (None: unchanged)."""
    path = source_path(MODULES[name].module)
    tree = ast.parse(path.read_text(), str(path))
    if index is not None:
        tree = _Mutator(MODULES[name].scope, apply=index).visit(tree)
        ast.fix_missing_locations(tree)
    return compile(tree, str(path), "exec")


class _MutantFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Loads one module from a code object instead of its file."""

    def __init__(self, module: str, code: Any) -> None:
        self.module, self.code = module, code

    def find_spec(self, fullname, path=None, target=None):
        if fullname != self.module:
            return None
        return importlib.util.spec_from_loader(fullname, self, origin=self.code.co_filename)

    def create_module(self, spec):
        return None

    def exec_module(self, module) -> None:
        module.__file__ = self.code.co_filename
        exec(self.code, module.__dict__)


def _pytest_args(tests: list[str]) -> list[str]:
    plugins = ["-p", "_hypothesis_pytestplugin"] if importlib.util.find_spec("_hypothesis_pytestplugin") else []
    return [*tests, "-x", "-q", "-p", "no:cacheprovider", *plugins, "--rootdir", str(REPO), "-W", "ignore"]


def _in_repo(path: str | None) -> bool:
    """A file of this repository's own code (not of a virtual environment inside it)."""
    return bool(path) and path.startswith(f"{REPO}{os.sep}") and f"{os.sep}.venv{os.sep}" not in path


def _child(name: str, index: int | None, scratch: str, log: str, tests: list[str] | None) -> None:
    """In the forked child: the mutant in place of the module, then ``tests`` (None: all of the
    module's tests, measuring which test runs which line into ``scratch``/lines.json); never returns."""
    try:
        # every module of this repository is imported anew (the tests too: a test module imported
        # before, by a pytest that runs this benchmark, would still hold the real module)
        for mod in [m for m, v in list(sys.modules.items())
                    if m != "__main__" and _in_repo(getattr(v, "__file__", None))]:
            del sys.modules[mod]
        sys.meta_path.insert(0, _MutantFinder(MODULES[name].module, mutated_code(name, index)))
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.chdir(scratch)
        os.environ["PYTEST_DISABLE_PLUGIN_AUTOLOAD"] = "1"  # only Hypothesis's plugin (_pytest_args): a faster start
        import pytest

        if tests is not None:
            os._exit(int(pytest.main(_pytest_args(tests))))
        import coverage

        cov = coverage.Coverage(data_file=None, config_file=False, include=[str(source_path(MODULES[name].module))])
        cov.set_option("run:dynamic_context", "test_function")
        cov.start()
        rc = pytest.main(_pytest_args([str(REPO / t) for t in MODULES[name].tests]))
        cov.stop()
        by_line = cov.get_data().contexts_by_lineno(str(source_path(MODULES[name].module)))
        Path(scratch, "lines.json").write_text(json.dumps({str(k): sorted(v) for k, v in by_line.items()}))
        os._exit(int(rc))
    except BaseException:  # noqa: BLE001  (any failure of the child is a killed mutant, never a hang)
        os._exit(99)


def run_one(name: str, index: int | None, cpu_limit_s: float, scratch: str,
            tests: list[str] | None = None) -> tuple[str, float]:
    """("killed" | "survived" | "timeout", CPU seconds) for mutant ``index`` (None: the unmutated
    module, all its tests, measuring which test runs which line) against ``tests``.

    The limit is on the child's CPU time (RLIMIT_CPU), so a loaded machine slows a run down
    without making it a timeout; a child that waits without using CPU (a mutant that blocks)
    is killed after ``WALL_FACTOR`` times the CPU limit of wall time."""
    log = os.path.join(scratch, "pytest.log")
    t0 = time.monotonic()
    pid = os.fork()
    if pid == 0:
        limit = int(math.ceil(cpu_limit_s))
        resource.setrlimit(resource.RLIMIT_CPU, (limit, limit + 5))
        _child(name, index, scratch, log, tests)
    deadline = t0 + WALL_FACTOR * cpu_limit_s
    while True:
        done, status, usage = os.wait4(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            _, _, usage = os.wait4(pid, 0)
            return "timeout", usage.ru_utime + usage.ru_stime
        time.sleep(0.02)
    cpu_s = usage.ru_utime + usage.ru_stime
    if os.WIFSIGNALED(status) and os.WTERMSIG(status) in (signal.SIGXCPU, signal.SIGKILL):
        return "timeout", cpu_s
    return ("survived" if os.waitstatus_to_exitcode(status) == 0 else "killed"), cpu_s


def tests_of(name: str, by_line: dict[int, list[str]], m: Mutant) -> list[str]:
    """The pytest node ids of the module's tests that run any line of mutant ``m``: coverage's
    ``test_function`` contexts (``test_mod.test_fn`` or ``test_mod.Class.test_fn``). A line run
    outside any test (a fixture) selects all the module's tests."""
    contexts = {c for line in range(m.line, m.last_line + 1) for c in by_line.get(line, ())}
    if "" in contexts:
        return [str(REPO / t) for t in MODULES[name].tests]
    files = {Path(t).stem: REPO / t for t in MODULES[name].tests}
    out = []
    for c in sorted(contexts):
        mod, _, fn = c.partition(".")
        if mod in files:
            out.append(f"{files[mod]}::{fn.replace('.', '::')}")
    return out


def _run_all(name: str, todo: list[Mutant], by_line: dict[int, list[str]], limit: float, scratch: str,
             jobs: int) -> Iterator[tuple[Mutant, list[str], str]]:
    """(mutant, the tests run, status) for each mutant, in order, ``jobs`` children at a time
    (each in its own scratch folder; a mutant no test runs survives without a child)."""
    from concurrent.futures import ThreadPoolExecutor
    from queue import Queue

    folders: Queue[str] = Queue()
    for j in range(jobs):
        os.makedirs(os.path.join(scratch, f"job{j}"), exist_ok=True)
        folders.put(os.path.join(scratch, f"job{j}"))

    def one(m: Mutant) -> tuple[Mutant, list[str], str]:
        tests = tests_of(name, by_line, m)
        if not tests:
            return m, tests, "survived"
        folder = folders.get()
        try:
            return m, tests, run_one(name, m.index, limit, folder, tests)[0]
        finally:
            folders.put(folder)

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        yield from pool.map(one, todo)


def run_benchmark(names: list[str], max_mutants: int | None, timeout_s: float | None,
                  progress: bool = True, jobs: int = 1) -> dict[str, Any]:
    import importlib

    for lib in PRELOAD:
        try:
            importlib.import_module(lib)
        except ImportError:
            pass
    out: dict[str, Any] = {"modules": {}, "survivors": [], "explained": []}
    with tempfile.TemporaryDirectory(prefix="cf_mutation_") as scratch:
        for name in names:
            status, clean_s = run_one(name, None, timeout_s or 3600.0, scratch)
            if status != "survived":
                raise RuntimeError(f"{name}: its tests ({', '.join(MODULES[name].tests)}) do not pass unmutated "
                                   f"(see {scratch}/pytest.log)")
            limit = timeout_s or max(20.0, 3.0 * clean_s)
            by_line = {int(k): v for k, v in json.loads(Path(scratch, "lines.json").read_text()).items()}
            todo = mutants(name)[:max_mutants]
            counts = {"mutants": len(todo), "killed": 0, "timeout": 0, "survived": 0, "not_run": 0,
                      "clean_run_cpu_s": round(clean_s, 1)}
            t0 = time.monotonic()
            for k, (m, tests, status) in enumerate(_run_all(name, todo, by_line, limit, scratch, jobs)):
                counts["not_run"] += not tests
                counts["survived" if status == "survived" else "killed"] += 1
                counts["timeout"] += status == "timeout"
                if status == "survived":
                    row = asdict(m) | {"key": m.key, "tests_run": len(tests)}
                    if m.key in EQUIVALENT:
                        out["explained"].append(row | {"reason": EQUIVALENT[m.key]})
                    else:
                        out["survivors"].append(row)
                        if progress:
                            print(f"\nSURVIVED: {m.key}", file=sys.stderr)
                if progress:
                    print(f"\r{name}: {k + 1}/{len(todo)} mutants, {counts['survived']} survived", end="",
                          file=sys.stderr, flush=True)
            if progress:
                print(file=sys.stderr)
            counts["wall_s"] = round(time.monotonic() - t0, 1)
            counts["score"] = counts["killed"] / counts["mutants"] if counts["mutants"] else None
            out["modules"][name] = counts
    out["unexplained_survivors"] = len(out["survivors"])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench mutation", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--module", nargs="+", choices=sorted(MODULES), default=list(MODULES), metavar="NAME",
                   help=f"the modules to mutate: {', '.join(MODULES)} (default: all)")
    p.add_argument("--max-mutants", type=int, default=None, metavar="N",
                   help="only the first N mutants of each module (a smoke test: --module kinematics --max-mutants 3)")
    p.add_argument("--timeout-s", type=float, default=None, metavar="S",
                   help="a mutant whose tests use more CPU time is killed, counted as killed "
                        "(default: 3 x the unmutated run's, at least 20 s)")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="mutants run at the same time (default 1)")
    p.add_argument("--list", action="store_true", help="print the mutants and exit (nothing is run)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if ((args.max_mutants is not None and args.max_mutants < 1) or (args.timeout_s is not None and not args.timeout_s > 0)
            or args.jobs < 1):
        print("cf-bench mutation: error: --max-mutants and --jobs must be >= 1, --timeout-s > 0", file=sys.stderr)
        return 2
    from runtime.common.output_paths import check_outputs

    check_outputs({"--json": args.json})
    if args.list:
        for name in args.module:
            for m in mutants(name)[:args.max_mutants]:
                print(f"{source_path(MODULES[name].module).relative_to(REPO)}:{m.line}: {m.where}: {m.change}")
        return 0
    try:
        r = run_benchmark(args.module, args.max_mutants, args.timeout_s, jobs=args.jobs)
    except RuntimeError as exc:
        print(f"cf-bench mutation: error: {exc}", file=sys.stderr)
        return 2
    print(f"{'module':<14}{'mutants':>8}{'killed':>8}{'timeout':>8}{'survived':>9}{'not run':>8}{'score':>7}"
          f"{'wall s':>8}")
    for name, c in r["modules"].items():
        score = f"{c['score']:.3f}" if c["score"] is not None else "-"
        print(f"{name:<14}{c['mutants']:>8}{c['killed']:>8}{c['timeout']:>8}{c['survived']:>9}{c['not_run']:>8}"
              f"{score:>7}{c['wall_s']:>8}")
    for row in r["explained"]:
        print(f"equivalent: {row['key']}  ({row['reason']})")
    for row in r["survivors"]:
        path = source_path(MODULES[row["target"]].module).relative_to(REPO)
        unrun = "" if row["tests_run"] else ", no test runs it"
        print(f"SURVIVED: {path}:{row['line']}: {row['where']}: {row['code']}  [{row['change']}{unrun}]")
    print(f"unexplained survivors: {r['unexplained_survivors']}")
    if args.json:
        from runtime.common.atomic import write_text_atomic

        write_text_atomic(args.json, json.dumps(r, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
