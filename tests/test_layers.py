"""The package's layers hold (docs/layout.md): every import of every module, at its top
or inside a function, read from the source. The layers, lowest first:
  core       rvggt_jax (the network, stream, retrieval, weights and their formats in
             `porting`, training, data, eval, and the plumbing every layer shares);
  converter  weights_convert (the converter's command line);
  tool       rvggt_jax.app and rvggt_jax.cli (`rvggt`).
A module imports only its own layer and those below. `rvggt_jax.testing` (random models
for tests and benchmarks) is imported by no production module."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYERS = {"core": 0, "converter": 1, "tool": 2}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> str | None:
    if (
        module == "rvggt_jax.cli"
        or module.startswith(("rvggt_jax.app.", "rvggt_jax.cli."))
        or module == "rvggt_jax.app"
    ):
        return "tool"
    if module == "weights_convert" or module.startswith("weights_convert."):
        return "converter"
    if module == "rvggt_jax.testing":
        return "testing"
    if module == "rvggt_jax" or module.startswith("rvggt_jax."):
        return "core"
    return None  # a third-party or standard module


def _imports(path: Path, module: str | None = None) -> list[str]:
    """Every module `path` imports (`from a import b` counts a.b too: b may be a module):
    absolute and relative imports (resolved from `module`, by default the file's own
    name), and `importlib.import_module` of a literal name."""
    package = (module or _module_name(path)).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join([*base, *([node.module] if node.module else [])])
            names += [module] if node.module or not node.level else []
            names += [f"{module}.{alias.name}" for alias in node.names]
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            names.append(node.args[0].value)
    return names


def _production_modules() -> list[Path]:
    return sorted([*(REPO / "rvggt_jax").rglob("*.py"), *(REPO / "weights_convert").rglob("*.py")])


def test_each_module_imports_only_its_layer_and_those_below():
    broken = []
    modules = _production_modules()
    assert len(modules) > 60  # the walk found the package
    for path in modules:
        me = _module_name(path)
        mine = _layer(me)
        for name in _imports(path):
            theirs = _layer(name)
            if theirs is None or me == "rvggt_jax.testing":
                continue
            if theirs == "testing" or LAYERS[theirs] > LAYERS[mine]:
                broken.append(f"{me} ({mine}) imports {name} ({theirs})")
    assert not broken, "\n".join(broken)


def test_the_check_sees_imports_inside_functions(tmp_path):
    """The walk is not fooled by a lazy import, the kind the converter and the checkpoint
    loader used to cross the layers with."""
    probe = tmp_path / "probe.py"
    probe.write_text(
        "def f():\n    from rvggt_jax.app import UserError\n    import weights_convert.x\n"
        "    from ..app import frames\n    from . import sibling\n"
        "    importlib.import_module('rvggt_jax.cli')\n"
    )
    found = set(_imports(probe, "rvggt_jax.nn.probe"))
    assert {"rvggt_jax.app", "rvggt_jax.app.UserError", "weights_convert.x"} <= found
    assert {"rvggt_jax.app", "rvggt_jax.app.frames", "rvggt_jax.nn.sibling", "rvggt_jax.cli"} <= found
    assert _layer("rvggt_jax.app.reconstruct") == "tool" and _layer("rvggt_jax.porting.convert") == "core"


# What a pure network function has no use for: processes, compilers, native libraries,
# file locks, threads and clocks (the kernel's build, its cache and `auto`'s timing live in
# rvggt_jax/kernels and rvggt_jax/attention_choice.py).
IMPURE = ("subprocess", "ctypes", "fcntl", "threading", "time", "tempfile", "shutil", "platform", "signal")


def test_nn_holds_pure_network_functions_only():
    modules = sorted((REPO / "rvggt_jax" / "nn").glob("*.py"))
    assert len(modules) >= 8
    found = [(p.name, n) for p in modules for n in _imports(p) if n.split(".")[0] in IMPURE]
    assert not found, found
    assert not [p.name for p in (REPO / "rvggt_jax" / "nn").iterdir() if p.suffix in (".cc", ".h")]


def _package(module: str) -> str:
    """A module's subpackage of rvggt_jax ("nn", "app", ...); the root's own modules are
    each their own node ("rvggt_jax.stream")."""
    parts = module.split(".")
    if parts[0] != "rvggt_jax" or len(parts) == 1:
        return parts[0]
    return parts[1] if (REPO / "rvggt_jax" / parts[1]).is_dir() else module


def test_no_two_subpackages_import_each_other():
    """Between the subpackages (nn, kernels, porting, training, data, eval, app, weights)
    and weights_convert, the imports form no cycle of two: a subpackage is a layer."""
    edges = set()
    for path in _production_modules():
        me = _package(_module_name(path))
        for name in _imports(path):
            if _layer(name) is not None and (them := _package(name)) != me:
                edges.add((me, them))
    folders = {p.name for p in (REPO / "rvggt_jax").iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert {"nn", "kernels", "app"} <= folders
    mutual = sorted((a, b) for a, b in edges if (b, a) in edges and a < b and {a, b} & (folders | {"weights_convert"}))
    assert not mutual, mutual
