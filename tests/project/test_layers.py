"""The layer contract: lower layers never import higher ones, and no import circle exists.

Layers, lowest first (docs/development.md):

    margins.core  <  errormodels  <  margins.io  <  margins.case  <  margins.engine
      <  margins.outputs | margins.characterise  <  margins.service  <  margins.certify | margins.studies  <  cli

A module may import its own layer and the layers below; siblings (outputs and characterise,
certify and studies) do not import each other; so errormodels sees only margins.core. Every import counts,
also those inside functions. The package `margins` itself (the public API) resolves its names
lazily and imports none of them. The checker is tested on a tree with a backwards import, so the
contract test can fail.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import margins
from tests import casekit

ROOT = casekit.ROOT
PACKAGES = ("margins", "errormodels", "cli")
LAYERS = [("margins.core",), ("errormodels",), ("margins.io",), ("margins.case",), ("margins.engine",),
          ("margins.outputs", "margins.characterise"), ("margins.service",), ("margins.certify", "margins.studies"),
          ("cli",)]
MAX_LINES, LONG_MODULES = 470, {"margins.engine.kernel"}      # the kernel is one piece on purpose


def modules(root: Path) -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = f.relative_to(root).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def imports_of(name: str, path: Path, known: dict) -> set[str]:
    """Project modules that `name` imports (anywhere in the file), resolved to module names."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def layer_of(name: str) -> int | None:
    for i, group in enumerate(LAYERS):
        if any(name == g or name.startswith(g + ".") for g in group):
            return i
    return None


def group_of(name: str) -> str | None:
    return next((g for group in LAYERS for g in group if name == g or name.startswith(g + ".")), None)


def violations(root: Path) -> list[str]:
    known = modules(root)
    bad = []
    for name, path in known.items():
        deps = imports_of(name, path, known)
        if name == "margins":
            bad += [f"margins (the API) imports {d}: resolve it lazily in _API" for d in sorted(deps)]
            continue
        mine, me = layer_of(name), group_of(name)
        if mine is None:
            bad.append(f"{name}: in no layer")
            continue
        for d in sorted(deps):
            theirs, them = layer_of(d), group_of(d)
            if d == "margins":
                continue                      # the package root only gives __version__
            if theirs is None or theirs > mine:
                bad.append(f"{name} (layer {me}) imports {d} (layer {them}): a lower layer imports a higher one")
            elif theirs == mine and me != them:
                bad.append(f"{name} imports its sibling layer's {d}")
    return bad


def circles(root: Path) -> list[list[str]]:
    """Strongly connected components of more than one module in the import graph (Tarjan)."""
    known = modules(root)
    graph = {n: imports_of(n, p, known) for n, p in known.items()}
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_lower_layer_imports_a_higher_one():
    assert violations(ROOT) == []


def test_no_import_circle():
    assert circles(ROOT) == []


def test_modules_stay_small():
    long = {n: len(p.read_text().splitlines()) for n, p in modules(ROOT).items()
            if n not in LONG_MODULES and len(p.read_text().splitlines()) > MAX_LINES}
    assert long == {}


def test_every_subpackage_says_what_lives_there_and_what_it_may_import():
    for name, path in modules(ROOT).items():
        if path.name == "__init__.py" and name.startswith("margins."):
            doc = ast.get_docstring(ast.parse(path.read_text())) or ""
            assert "import" in doc.lower() and len(doc.splitlines()) <= 3, name


def test_public_api_resolves_every_name():
    for name in margins.__all__:
        assert getattr(margins, name) is not None, name
    for name, module in margins._API.items():
        assert getattr(importlib.import_module(module), name) is getattr(margins, name)
    with pytest.raises(AttributeError):
        _ = margins.no_such_name


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        f = tmp_path / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(text)
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir(exist_ok=True)
        (tmp_path / pkg / "__init__.py").touch()
    return tmp_path


def test_the_checker_finds_a_backwards_import_a_sibling_import_and_a_circle(tmp_path):
    root = _tree(tmp_path, {
        "margins/core/__init__.py": "", "margins/core/geometry.py": "from margins.engine import growth\n",
        "margins/engine/__init__.py": "", "margins/engine/growth.py": "from ..core import geometry\n",
        "margins/outputs/__init__.py": "", "margins/outputs/report.py": "def f():\n    import margins.characterise.tre\n",
        "margins/characterise/__init__.py": "", "margins/characterise/tre.py": "",
        "errormodels/robot.py": "from margins.io import images\n",
        "margins/io/__init__.py": "", "margins/io/images.py": "",
    })
    found = violations(root)
    assert any("margins.core.geometry (layer margins.core) imports margins.engine.growth" in v for v in found)
    assert any("margins.outputs.report imports its sibling layer's margins.characterise.tre" in v for v in found)
    assert any("errormodels.robot (layer errormodels) imports margins.io.images" in v for v in found)
    assert circles(root) == [["margins.core.geometry", "margins.engine.growth"]]
