"""The import contract of docs/architecture.md, read from the source with `ast`: layers that
point down (the table in that document), no import cycle among FaceLight's modules, no private
name imported from another module, a core that never imports Blender, and FaceLight's own
modules imported at module top (a function-level import hides a cycle; only heavy optional
third-party modules may be imported where they are used)."""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORE = "facelight_addon"
#: the Blender side: the extension's own packages beside the core
BLENDER_SIDE = ("blender_render", "operators", "panels")
#: the only modules the core may import inside a function: heavy, optional, or slow to load
LOCAL_IMPORT_ALLOWED = {"OpenEXR", "Imath", "numba", "matplotlib", "embreex", "dask", "distributed"}
NEVER_IN_CORE = {"bpy", "mathutils", "bmesh", *BLENDER_SIDE}


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the imported module (absolute)
    names: tuple[str, ...]  # names taken from it (from-imports), else ()
    local: bool  # inside a function
    line: int


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Dotted name -> file, for the core and the Blender side."""
    out = {}
    for top in (CORE, *BLENDER_SIDE):
        for p in sorted((root / top).rglob("*.py")):
            parts = p.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = p
    return out


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[Import] = []

    def visit(node, local):
        for child in ast.iter_child_nodes(node):
            inner = local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for a in child.names:
                    found.append(Import(name, a.name, (), local, child.lineno))
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package.split(".")
                    base = base[:len(base) - (child.level - 1)]
                    target = ".".join(base + ([child.module] if child.module else []))
                else:
                    target = child.module or ""
                names = tuple(a.name for a in child.names)
                subs = [f"{target}.{n}" for n in names if f"{target}.{n}" in modules]
                for t in subs:  # `from . import x`: an import of module x
                    found.append(Import(name, t, (), local, child.lineno))
                rest = tuple(n for n in names if f"{target}.{n}" not in modules)
                if rest or not subs:
                    found.append(Import(name, target, rest, local, child.lineno))
            visit(child, inner)

    visit(tree, False)
    return found


def all_imports(root: Path = ROOT) -> tuple[dict[str, Path], list[Import]]:
    modules = module_files(root)
    return modules, [i for n, p in modules.items() for i in imports_of(n, p, modules)]


def own(target: str, modules) -> str | None:
    """The FaceLight module an import target names (a module, or a package's __init__)."""
    while target and target not in modules:
        target = target.rpartition(".")[0]
    return target or None


def cycles(modules, imports) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), over every own import,
    top-level or local."""
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for i in imports:
        t = own(i.target, modules)
        if t and t != i.module and not i.module.startswith(t + "."):  # a package's own children
            graph[i.module].add(t)
    index, low, stack, on, out = {}, {}, [], set(), []
    sys.setrecursionlimit(max(10000, sys.getrecursionlimit()))

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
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
            strong(v)
    return out


def private_imports(modules, imports) -> list[str]:
    out = []
    for i in imports:
        if own(i.target, modules) is None:
            continue
        for n in i.names:
            if n.startswith("_") and not n.startswith("__"):
                out.append(f"{i.module}:{i.line} imports {n} from {i.target}")
    return out


def private_attributes(modules: dict[str, Path]) -> list[str]:
    """`mod._name` where `mod` is another FaceLight module bound by an import (the same breach
    as importing `_name`, written as an attribute)."""
    out = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        mods = {(i.line, i.target.rpartition(".")[2]): i.target for i in imports_of(name, path, modules)
                if not i.names and own(i.target, modules) == i.target and i.target != name}
        aliases = {}
        for node in ast.walk(tree):  # `from . import x as y`, `import a.b as y`: the names they bind
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for a in node.names:
                    target = mods.get((node.lineno, a.name.rpartition(".")[2]))
                    if target:
                        aliases[a.asname or a.name.rpartition(".")[2]] = target
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                out.append(f"{name}:{node.lineno} uses {node.attr} of {aliases[node.value.id]}")
    return sorted(set(out))


def blender_in_core(modules, imports) -> list[str]:
    return [f"{i.module}:{i.line} imports {i.target}" for i in imports
            if i.module.split(".")[0] == CORE and i.target.split(".")[0] in NEVER_IN_CORE]


def local_imports_in_core(modules, imports) -> list[str]:
    return [f"{i.module}:{i.line} imports {i.target} inside a function" for i in imports
            if i.local and i.module.split(".")[0] == CORE and i.target.split(".")[0] not in LOCAL_IMPORT_ALLOWED]


def layer_table(doc: Path = ROOT / "docs" / "architecture.md") -> list[tuple[str, list[str]]]:
    """[(layer, [core module, ...]), ...] lowest first, from docs/architecture.md's layer table: a
    layer is one sub-package of the core (the app layer: the core's top), its modules are named
    relative to it, and the package's own `__init__` belongs to it."""
    text = doc.read_text(encoding="utf-8")
    rows = text.split("<!-- layers:", 1)[1].split("\n\n", 1)[0].splitlines()[3:]
    out = []
    for row in rows:
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        package = cells[1].strip("`/").replace("/", ".")
        package = CORE if package == CORE else f"{CORE}.{package}"
        mods = [m.strip().replace("\\_", "_") for m in cells[2].split(",")]
        out.append((cells[0], [package] + [f"{package}.{m}" for m in mods]))
    return out


def upward_imports(modules, imports, layers) -> list[str]:
    rank = {m: k for k, (_, mods) in enumerate(layers) for m in mods}
    name = {k: layer for k, (layer, _) in enumerate(layers)}
    out = []
    for i in imports:
        t = own(i.target, modules)
        if t is None or i.module not in rank or t not in rank or i.module.startswith(t + "."):
            continue
        if rank[t] > rank[i.module]:
            out.append(f"{i.module}:{i.line} ({name[rank[i.module]]}) imports {t} ({name[rank[t]]})")
    return out


# --- the contract ----------------------------------------------------------------------------------
def test_every_core_module_has_one_layer():
    modules, _ = all_imports()
    listed = [m for _, mods in layer_table() for m in mods]
    core = sorted(m for m in modules if m.split(".")[0] == CORE)
    assert sorted(set(listed)) == sorted(listed), "a module is listed in two layers"
    assert sorted(listed) == core


def test_layers_point_down():
    modules, imports = all_imports()
    assert upward_imports(modules, imports, layer_table()) == []


def test_no_import_cycle():
    modules, imports = all_imports()
    assert cycles(modules, imports) == []


def test_no_private_name_is_imported_from_another_module():
    modules, imports = all_imports()
    assert private_imports(modules, imports) == []


def test_no_private_name_is_used_as_another_modules_attribute():
    modules, _ = all_imports()
    assert private_attributes(modules) == []


def test_the_core_never_imports_blender():
    modules, imports = all_imports()
    assert blender_in_core(modules, imports) == []


def test_the_core_imports_its_modules_at_module_top():
    modules, imports = all_imports()
    assert local_imports_in_core(modules, imports) == []


# --- the checks themselves, on a small made-up tree --------------------------------------------------
def _tree(tmp_path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for top in BLENDER_SIDE:
        (tmp_path / top).mkdir(exist_ok=True)
    return tmp_path


def test_the_checks_catch_what_they_forbid(tmp_path):
    root = _tree(tmp_path, {
        f"{CORE}/__init__.py": "",
        f"{CORE}/a.py": "from .b import thing\n",
        f"{CORE}/b.py": "def f():\n    from .a import _hidden\n    import bpy\n    import numba\n",
        f"{CORE}/c.py": "from . import a\nimport numpy\nfrom . import b as bee\nbee._x = a.public\n",
    })
    modules, imports = all_imports(root)
    assert cycles(modules, imports) == [[f"{CORE}.a", f"{CORE}.b"]]
    assert private_imports(modules, imports) == [f"{CORE}.b:2 imports _hidden from {CORE}.a"]
    assert private_attributes(modules) == [f"{CORE}.c:4 uses _x of {CORE}.b"]
    assert blender_in_core(modules, imports) == [f"{CORE}.b:3 imports bpy"]
    assert local_imports_in_core(modules, imports) == [f"{CORE}.b:2 imports {CORE}.a inside a function",
                                                       f"{CORE}.b:3 imports bpy inside a function"]
    layers = [("low", [f"{CORE}.a"]), ("high", [f"{CORE}.b", f"{CORE}.c", CORE])]
    assert upward_imports(modules, imports, layers) == [f"{CORE}.a:1 (low) imports {CORE}.b (high)"]


# --- named ids: each has its words in its one table ----------------------------------------------------
def test_every_id_has_its_words_in_its_one_table():
    """Plan decisions, progress stages and calibration decisions are matched by id; each id has
    its words in the one table beside it, and no table holds words for an id that is gone."""
    from facelight_addon.appearance.fit.plan import DECISION_TEXT, Decision
    from facelight_addon.base.progress import STAGE_WORDS, Stage
    from facelight_addon.lights.decisions import LIGHT_DECISIONS, LightDecision

    for ids, table in ((Decision, DECISION_TEXT), (Stage, STAGE_WORDS), (LightDecision, LIGHT_DECISIONS)):
        assert set(table) == set(ids), ids.__name__
        assert all(isinstance(v, str) and v.strip() for v in table.values()), ids.__name__
        assert len({str(i) for i in ids}) == len(ids)  # ids are unique strings


def test_a_step_survives_its_json_line():
    """`--progress json` (cli) writes what the compare job reads back: one place for both ends."""
    import numpy as np

    from facelight_addon.base.progress import Stage, json_line, step, step_of_line

    line = json_line(step(Stage.COMPOSE, "compare: cam00: RMSE 7.8 %", camera="cam00", rmse_pct=np.float32(7.5)), 0.95)
    back = step_of_line(line)
    assert (str(back), back.stage, back.info) == ("compare: cam00: RMSE 7.8 %", Stage.COMPOSE,
                                                  {"camera": "cam00", "rmse_pct": 7.5})
    plain = step_of_line(json_line("wrote x"))
    assert str(plain) == "wrote x" and plain.stage is None
