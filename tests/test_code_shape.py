"""Functions stay small enough to read whole: no function in rvggt_jax is over 80 lines
or takes more than 8 parameters (self and cls aside). Argparse tables are exempt: a
function that is mostly `add_argument` calls is a table, however long, and splitting it
would only scatter the flags."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MAX_LINES, MAX_PARAMETERS = 80, 8
_TABLE_CALLS = {"add_argument", "add_parser", "add_argument_group", "add_mutually_exclusive_group", "set_defaults"}


def _parameters(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    a = fn.args
    names = [*a.posonlyargs, *a.args, *a.kwonlyargs, *([a.vararg] if a.vararg else []), *([a.kwarg] if a.kwarg else [])]
    return len([n for n in names if n.arg not in ("self", "cls")])


def _is_argparse_table(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    """At least three quarters of its statements (docstring aside) are argparse calls."""
    body = [s for s in fn.body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant))]
    calls = 0
    for statement in body:
        value = getattr(statement, "value", None)
        if isinstance(value, ast.Call) and getattr(value.func, "attr", None) in _TABLE_CALLS:
            calls += 1
    return bool(body) and calls >= 0.75 * len(body)


def _offenders(source: str, where: str) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        lines, parameters = node.end_lineno - node.lineno + 1, _parameters(node)
        if parameters > MAX_PARAMETERS or (lines > MAX_LINES and not _is_argparse_table(node)):
            found.append(f"{where}:{node.lineno} {node.name}: {lines} lines, {parameters} parameters")
    return found


def test_no_function_is_over_80_lines_or_8_parameters():
    modules = sorted((REPO / "rvggt_jax").rglob("*.py"))
    assert len(modules) > 60  # the walk found the package
    offenders = [o for path in modules for o in _offenders(path.read_text(), str(path.relative_to(REPO)))]
    assert not offenders, "\n".join(offenders)


def test_the_check_counts_what_it_says():
    """It sees a long function, a wide one and a method's parameters (self aside), and
    exempts an argparse table but not a long function that only holds a few calls."""
    long_body = "\n".join(f"    x{i} = {i}" for i in range(81))
    table = "\n".join(f"    p.add_argument('--f{i}')" for i in range(90))
    source = (
        f"def long():\n{long_body}\n"
        "def wide(a, b, c, d, e, f, g, h, *, i): pass\n"
        "class C:\n    def eight(self, a, b, c, d, e, f, g, h): pass\n"
        f"def table(p):\n{table}\n"
    )
    found = _offenders(source, "probe")
    assert [o.split()[1] for o in found] == ["long:", "wide:"], found
