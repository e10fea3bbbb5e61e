"""Mutation check of the pure kernels, outside the default suite:

    python tests/mutation.py                      # every module below, its own tests
    python tests/mutation.py hjm_jax/filters/resampling.py

Each mutant changes one operator or constant of one module (+ and -, * and /, < and <=,
> and >=, == and !=, `and` and `or`, a number n to n + 1, True and False, a unary minus
dropped), in a scratch copy of the repository; the module's tests then run against it in a
fresh interpreter. The unmutated code runs first and must pass; then a mutant is killed only
when a test fails (pytest's exit status 1: not a collection error, a missing test or a hang,
which are reported as such). A mutant no test notices "survives" and is listed with its line.

Why not mutmut: mutmut 3 switches mutants inside forked copies of one process, and a jitted
function's compiled program (traced once, before the fork) would keep running the original
code, so its mutants would all look killed or all survive; a fresh process per mutant is
slower and exact.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Module -> (the tests that cover it, run with -x: the first failure kills the mutant; the
# functions mutated, None for all). The projection formula is written once, in
# data/calibration.py, for NumPy and JAX alike.
TARGETS = {
    "hjm_jax/filters/resampling.py": (["tests/test_resampling.py"], None),
    "hjm_jax/arm/kinematics.py": (["tests/test_kinematics.py"], None),
    "hjm_jax/data/calibration.py": (["tests/test_camera.py"], {"project_points"}),
    "hjm_jax/arm/appearance.py": (
        ["tests/test_appearance.py"],
        {
            "pack_rgb",
            "unpack_rgb",
            "_normalise",
            "bin_index",
            "word_bins",
            "histogram_of_bins",
            "hard_histogram",
            "soft_assignment",
            "soft_histogram",
            "bhattacharyya",
        },
    ),
    "hjm_jax/filters/base.py": (
        [
            "tests/test_resampling.py",
            "tests/test_filters.py::test_filter_matches_kalman",
            "tests/test_filters.py::test_lost_flags_follow_the_best_similarity_and_diagnostics_are_sane",
            "tests/test_filters.py::test_nan_likelihoods_never_reach_the_estimates",
            "tests/test_filters.py::test_recovery_schedule_against_a_loop",
            "tests/test_filters.py::test_reweight_evidence_and_bad_likelihoods",
        ],
        {
            "update_spread",
            "best_of",
            "lost_at",
            "safe_log_likelihood",
            "effective_sample_size",
            "resample_particles",
            "reweight",
            "trusted_weights",
            "weighted_mean",
        },
    ),
}
SWAPS = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.And: ast.Or,
    ast.Or: ast.And,
}


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr):
            if isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
                out.add(id(body[0].value))
    return out


def _lines(tree: ast.AST, functions: set[str] | None) -> set[int] | None:
    if functions is None:
        return None
    return {
        line
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef) and node.name in functions
        for line in range(node.lineno, node.end_lineno + 1)
    }


def sites(tree: ast.AST, functions: set[str] | None = None) -> list[tuple[int, str, tuple]]:
    """(line, description, (index, how)) per mutation of the tree, in walk order, within
    `functions` (all when None)."""
    lines = _lines(tree, functions)
    skip = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.BinOp) and type(node.op) in SWAPS:
            new = SWAPS[type(node.op)]
            found.append((node, f"{type(node.op).__name__} -> {new.__name__}", ("op", new)))
        elif isinstance(node, ast.BoolOp) and type(node.op) in SWAPS:
            new = SWAPS[type(node.op)]
            found.append((node, f"{type(node.op).__name__} -> {new.__name__}", ("op", new)))
        elif isinstance(node, ast.Compare):
            for k, op in enumerate(node.ops):
                if type(op) in SWAPS:
                    new = SWAPS[type(op)]
                    found.append((node, f"{type(op).__name__} -> {new.__name__}", ("cmp", k, new)))
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            found.append((node, "unary minus dropped", ("neg",)))
        elif isinstance(node, ast.Constant) and id(node) not in skip:
            v = node.value
            if isinstance(v, bool):
                found.append((node, f"{v} -> {not v}", ("const", not v)))
            elif isinstance(v, (int, float)):
                found.append((node, f"{v!r} -> {v + 1!r}", ("const", v + 1)))
    return [
        (n.lineno, what, (i, how))
        for i, (n, what, how) in enumerate(found)
        if lines is None or n.lineno in lines
    ]


def mutate(source: str, index: int, how) -> str:
    tree = ast.parse(source)
    nodes = [n for n, *_ in _nodes(tree)]
    node = nodes[index]
    kind = how[0]
    if kind == "op":
        node.op = how[1]()
    elif kind == "cmp":
        node.ops[how[1]] = how[2]()
    elif kind == "neg":
        parent = next(p for p in ast.walk(tree) for c in ast.iter_child_nodes(p) if c is node)
        for field, value in ast.iter_fields(parent):
            if value is node:
                setattr(parent, field, node.operand)
            elif isinstance(value, list):
                setattr(parent, field, [node.operand if v is node else v for v in value])
    elif kind == "const":
        node.value = how[1]
    return ast.unparse(tree)


def _nodes(tree):
    """The mutable nodes in the same walk order as `sites` (one entry per site)."""
    skip = _docstrings(tree)
    for node in ast.walk(tree):
        if isinstance(node, (ast.BinOp, ast.BoolOp)) and type(node.op) in SWAPS:
            yield (node,)
        elif isinstance(node, ast.Compare):
            for op in node.ops:
                if type(op) in SWAPS:
                    yield (node,)
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            yield (node,)
        elif isinstance(node, ast.Constant) and id(node) not in skip:
            if isinstance(node.value, (bool, int, float)):
                yield (node,)


# pytest's exit statuses: 0 every test passed, 1 some test failed; anything else (2 a
# collection error or interruption, 3 an internal error, 4 a usage error, 5 no test collected)
# says nothing about the mutant's behaviour.
PASSED, FAILED = 0, 1


def outcome(returncode: int | None) -> str:
    """A mutant's outcome from its test run's exit status (None: the run timed out)."""
    if returncode == FAILED:
        return "killed"
    if returncode == PASSED:
        return "SURVIVED"
    return "timeout" if returncode is None else f"error (pytest exit {returncode})"


def run_tests(tests: list[str], scratch: Path) -> int | None:
    """The tests in a fresh interpreter on the scratch copy; pytest's exit status, or None
    when they run past the limit."""
    try:
        return subprocess.run(
            [sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider"]
            + tests,
            cwd=scratch,
            env={"PYTHONPATH": str(scratch), "PATH": "/usr/bin:/bin", "HOME": str(scratch)},
            capture_output=True,
            text=True,
            timeout=600,
        ).returncode
    except subprocess.TimeoutExpired:
        return None


def run(module: str, scratch: Path) -> tuple[int, dict[str, list[tuple[int, str]]]]:
    """Mutate `module` site by site; (mutants, {outcome: [(line, what)]}) for every outcome
    but "killed"."""
    tests, functions = TARGETS[module]
    path = scratch / module
    original = path.read_text()
    baseline = run_tests(tests, scratch)
    if baseline != PASSED:
        raise SystemExit(f"{module}: the unmutated code does not pass {tests}: {outcome(baseline)}")
    others: dict[str, list[tuple[int, str]]] = {}
    found = sites(ast.parse(original), functions)
    print(f"{module}: {len(found)} mutants (the unmutated code passes)", flush=True)
    for line, what, (index, how) in found:
        path.write_text(mutate(original, index, how))
        start = time.monotonic()
        try:
            result = outcome(run_tests(tests, scratch))
        finally:
            path.write_text(original)
        seconds = time.monotonic() - start
        print(f"  line {line:4d}  {what:<24} {result}  ({seconds:.0f} s)", flush=True)
        if result != "killed":
            others.setdefault(result, []).append((line, what))
    return len(found), others


def main() -> None:
    chosen = sys.argv[1:] or list(TARGETS)
    with tempfile.TemporaryDirectory(prefix="hjm-mutation-") as tmp:
        scratch = Path(tmp) / "repo"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(scratch)], check=True)
        summary = {module: run(module, scratch) for module in chosen}
    print("\nnot killed:")
    for module, (total, others) in summary.items():
        print(f"{module}: {total - sum(map(len, others.values()))} of {total} killed")
        for result, where in others.items():
            for line, what in where:
                print(f"  line {line}: {what}: {result}")


if __name__ == "__main__":
    main()
