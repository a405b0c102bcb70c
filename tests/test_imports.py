"""The project's modules import one another without a cycle (issue 42).

Every ``import`` and ``from ... import`` of a project module counts, at the top of a file or
inside a function (a function-level import is an edge too: it only defers the cycle). The
project's modules: the top-level ``*.py`` (``run_harness``, ``sac_common``, ...), the package
``envs`` (``envs`` is its ``__init__``, ``envs.go2`` ...) and ``scripts/*.py``, which import
each other by bare name (each script puts ``scripts/`` on ``sys.path``). ``from envs.go2 import
x`` is an edge to ``envs.go2`` only: Python runs a package's ``__init__`` before its
submodules, so a submodule's import of a sibling is not an import of the package's names.
``importlib.import_module("literal")`` counts; an import by a computed name cannot be seen.
"""

from __future__ import annotations

import ast
import os
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def project_modules(root: Path, packages=("envs",), flat_dirs=("scripts",)) -> dict[str, Path]:
    """Module name -> file: top-level ``*.py``, each package's ``*.py`` and each flat dir's ``*.py``."""
    mods = {p.stem: p for p in sorted(root.glob("*.py"))}
    for pkg in packages:
        for p in sorted((root / pkg).glob("*.py")):
            mods[pkg if p.stem == "__init__" else f"{pkg}.{p.stem}"] = p
    for d in flat_dirs:
        for p in sorted((root / d).glob("*.py")):
            if p.stem in mods:
                raise AssertionError(f"{d}/{p.name} and {mods[p.stem]} are both module {p.stem!r}")
            mods[p.stem] = p
    return mods


def _resolve(name: str, mods) -> str | None:
    """The longest prefix of the dotted ``name`` that is a project module (``import a.b.c``)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in mods:
            return ".".join(parts[:k])
    return None


def imports_of(mod: str, path: Path, mods) -> set[str]:
    """The project modules ``mod`` imports anywhere in its file (top level and inside functions)."""
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(_resolve(a.name, mods) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from . import x / from .m import x
                base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                src = ".".join(base + ([node.module] if node.module else []))
            else:
                src = node.module
            for a in node.names:  # from pkg import submodule -> the submodule; else the module itself
                out.add(f"{src}.{a.name}" if f"{src}.{a.name}" in mods else _resolve(src, mods))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.add(_resolve(node.args[0].value, mods))
    out.discard(None)
    out.discard(mod)
    return out


def import_graph(root: Path, **kw) -> dict[str, set[str]]:
    mods = project_modules(root, **kw)
    return {m: imports_of(m, p, mods) for m, p in mods.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or None (depth-first search, modules in sorted order)."""
    state = {}  # module -> 1 on the current path, 2 done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def test_the_project_has_no_import_cycle():
    graph = import_graph(ROOT)
    assert {"run_harness", "ppo_pegrad_go2", "envs", "envs.go2", "envs.go2_task", "envs.go2_warp", "bench_go2"} <= set(graph)
    # the two Go2 backends import the task module and not each other (the factory imports Warp's lazily)
    assert "envs.go2_task" in graph["envs.go2_warp"] and "envs.go2" not in graph["envs.go2_warp"]
    assert "envs.go2_warp" in graph["envs.go2"] and "envs.go2_task" in graph["envs.go2"]
    assert not (graph["envs.go2_task"] & {"envs.go2", "envs.go2_warp"})
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))


def test_the_cycle_finder_finds_a_cycle_through_a_function_level_import(tmp_path):
    _write(tmp_path, {
        "top.py": "import pkg.a\n",
        "pkg/__init__.py": "from pkg.b import helper  # noqa\n",
        "pkg/a.py": "def f():\n    from pkg import c\n    return c\n",
        "pkg/b.py": "helper = 1\n",
        "pkg/c.py": "from .d import g\n",
        "pkg/d.py": "import importlib\n\ndef g():\n    return importlib.import_module('pkg.a')\n",
        "tools/t1.py": "from t2 import x  # a flat dir: bare names\n",
        "tools/t2.py": "import top\nx = 1\n",
    })
    graph = import_graph(tmp_path, packages=("pkg",), flat_dirs=("tools",))
    assert graph["top"] == {"pkg.a"} and graph["pkg"] == {"pkg.b"} and graph["pkg.a"] == {"pkg.c"}
    assert graph["pkg.c"] == {"pkg.d"} and graph["pkg.d"] == {"pkg.a"} and graph["t1"] == {"t2"}
    assert find_cycle(graph) == ["pkg.a", "pkg.c", "pkg.d", "pkg.a"]
    (tmp_path / "pkg" / "d.py").write_text("def g():\n    return 1\n")  # cut the cycle
    assert find_cycle(import_graph(tmp_path, packages=("pkg",), flat_dirs=("tools",))) is None


def test_the_cycle_finder_on_a_two_module_cycle_and_a_package_importing_its_submodules(tmp_path):
    _write(tmp_path, {
        "x.py": "import y\n",
        "y.py": "def late():\n    import x\n    return x\n",
        "pkg/__init__.py": "from pkg.m import f  # noqa\n",
        "pkg/m.py": "from pkg.n import g  # noqa\n",  # a sibling, not the package: no cycle with pkg
        "pkg/n.py": "g = 1\n",
    })
    graph = import_graph(tmp_path, packages=("pkg",), flat_dirs=())
    assert graph["pkg.m"] == {"pkg.n"}
    assert find_cycle(graph) == ["x", "y", "x"]
    os.remove(tmp_path / "y.py")
    assert find_cycle(import_graph(tmp_path, packages=("pkg",), flat_dirs=())) is None
