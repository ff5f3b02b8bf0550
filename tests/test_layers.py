"""The package's layers only look down (docs/design.md, "Layout"): an AST walk over every
module, function-level imports included, checks each import against the layer rules and
finds import cycles between modules."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "physcap_jax"

# package -> the packages it may import (besides itself and the top-level physcap_jax)
ALLOWED = {
    "math": set(),
    "body": {"math"},
    "io": {"math", "body"},
    "sim": {"math", "body"},
    "vision": {"math", "body", "io"},
    "mocap": {"math", "body", "io"},
    "control": {"math", "body", "sim"},
    "inference": {"math", "body", "io", "sim", "control", "vision", "mocap"},
    "bench": {"math", "body", "io", "sim", "control", "vision", "mocap", "inference", "app"},
    "app": {"math", "body", "io", "sim", "control", "vision", "mocap", "inference"},
    "cli": {"math", "body", "io", "sim", "control", "vision", "mocap", "inference", "bench",
            "app"},
}
TOP_LEVEL = {"__init__", "__main__"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports(path: Path, me: str | None = None) -> list[tuple[int, str]]:
    """(line, imported module) of every physcap_jax import in a file, at any depth."""
    tree = ast.parse(path.read_text(), filename=str(path))
    me = me or _module_name(path)
    pkg = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("physcap_jax")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("physcap_jax"):
                continue
            # `from physcap_jax.sim import step` may name a module: count the submodule
            for a in node.names:
                sub = f"{mod}.{a.name}"
                is_mod = (PKG.parent / Path(*sub.split("."))).with_suffix(".py").is_file() or \
                    (PKG.parent / Path(*sub.split(".")) / "__init__.py").is_file()
                out.append((node.lineno, sub if is_mod else mod))
    return out


def _files():
    return sorted(PKG.rglob("*.py"))


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] not in TOP_LEVEL else None


def test_every_package_has_a_layer_rule():
    packages = {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert packages <= set(ALLOWED), f"packages without a layer rule: {packages - set(ALLOWED)}"
    stray = {p.name for p in PKG.iterdir() if p.is_dir() and p.name != "__pycache__"
             and any(p.glob("*.py")) and not (p / "__init__.py").is_file()}
    assert not stray, f"folders of modules without __init__.py: {stray}"
    loose = {p.stem for p in PKG.glob("*.py")} - TOP_LEVEL
    assert not loose, f"modules outside any layer: {loose}"


def _violations(f: Path, me: str) -> list[str]:
    src = _layer(me)
    if src is None:
        return []
    bad = []
    for line, mod in _imports(f, me):
        dst = _layer(mod)
        if dst is not None and dst != src and dst not in ALLOWED[src]:
            bad.append(f"{me}:{line}: {src} imports {mod}")
    return bad


def test_imports_point_down():
    bad = [v for f in _files() for v in _violations(f, _module_name(f))]
    assert not bad, "upward or sideways imports:\n" + "\n".join(bad)


def _graph() -> dict[str, set[str]]:
    mods = {_module_name(f): f for f in _files()}
    graph = {}
    for name, f in mods.items():
        deps = set()
        for _, mod in _imports(f):
            while mod not in mods and "." in mod:
                mod = mod.rpartition(".")[0]
            if mod in mods and mod != name and mod != "physcap_jax":
                deps.add(mod)
        graph[name] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    cycles = _cycles(_graph())
    assert not cycles, f"import cycles (function-level imports included): {cycles}"


def test_checker_sees_violations(tmp_path):
    """The checks themselves find a cycle, a function-level upward import and a relative
    one (so the tests above can fail)."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
    fake = tmp_path / "fake.py"
    fake.write_text("import numpy\nfrom physcap_jax.math import rotations\n\n\ndef f():\n"
                    "    from physcap_jax.app.simulate import simulate_scene\n"
                    "    from ..vision import camera\n")
    bad = _violations(fake, "physcap_jax.sim.fake")
    assert bad == ["physcap_jax.sim.fake:6: sim imports physcap_jax.app.simulate",
                   "physcap_jax.sim.fake:7: sim imports physcap_jax.vision.camera"], bad
    assert _violations(fake, "physcap_jax.cli.fake") == []


@pytest.mark.parametrize("package", ["sim", "vision", "mocap", "io", "body", "math"])
def test_lower_layers_import_no_heavy_front_ends(package):
    """Lower layers never reach the command line or the application layer."""
    for f in (PKG / package).rglob("*.py"):
        for line, mod in _imports(f):
            assert _layer(mod) not in {"cli", "app", "bench"}, f"{f}:{line}: {mod}"


def _all_names(tree: ast.Module) -> list[str] | None:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            return [ast.literal_eval(e) for e in node.value.elts]
    return None


def _top_level_names(tree: ast.Module) -> set[str]:
    names = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            for target in node.targets:
                elts = target.elts if isinstance(target, ast.Tuple) else [target]
                names |= {e.id for e in elts if isinstance(e, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def test_every_module_declares_its_public_api():
    """Each module lists its public names in ``__all__``, and each listed name exists."""
    missing, unknown = [], []
    for f in _files():
        if f.name in ("__init__.py", "__main__.py"):
            continue
        tree = ast.parse(f.read_text())
        names = _all_names(tree)
        if names is None:
            missing.append(str(f.relative_to(PKG.parent)))
            continue
        unknown += [f"{_module_name(f)}.{n}" for n in names if n not in _top_level_names(tree)]
    assert not missing, f"modules without __all__: {missing}"
    assert not unknown, f"__all__ names that are not defined: {unknown}"


def test_no_private_name_is_imported_from_another_module():
    """A `_name` used by another module belongs in its owner's public API."""
    bad = []
    for f in _files():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                    "physcap_jax"):
                bad += [f"{_module_name(f)}:{node.lineno}: {node.module}.{a.name}"
                        for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)
