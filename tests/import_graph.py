"""The layer table and the import-graph checker, shared by `tests/test_layers.py` and `docs/gen_layers.py`.

This file is the ONE place the dependency direction is written down. It is not a test module (pytest collects
only `test_*.py`); both users load it by path (`_load_import_graph` in each), because tests run in importlib
mode without `__init__.py` files and `docs/` is not a package.

What counts as an import: every `import x` / `from x import y` anywhere in a module's AST (module level, inside
functions and methods, under `try:` and under `if TYPE_CHECKING:`), plus `importlib.import_module("...")` and
`__import__("...")` with a literal name. Relative imports are resolved against the module's package.
`from pkg import name` is an edge to `pkg.name` when that is a module in the tree, else to `pkg`.
`TYPE_CHECKING` imports count like any other: they state a dependency of the code, and allowing them to close a
cycle would only hide the cycle from the checker, not from the reader. (They are tagged in the messages.)
Importing `a.b.c` also runs `a/__init__.py` and `a/b/__init__.py`; those implicit parent-package imports are not
edges here, only the module named is.

Units: `swarmctl.<sub>.*` belongs to unit `<sub>`; the top-level modules `swarmctl.errors`, `swarmctl.geo` and
`swarmctl.plots` are their own (leaf) units; `swarmctl` (`__init__.py`, the version) is the leaf `root`, and
`swarmctl.__main__` belongs to `cli`.
"""

from __future__ import annotations

import ast
import json
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

PACKAGE = "swarmctl"

# Bottom to top. A layer may import itself and the layers strictly below it.
LAYERS: tuple[str, ...] = (
    "mission", "sim", "envs", "safety", "telemetry", "sitl", "vehicles", "learn", "fly", "agent", "pipeline", "sweep",
    "cli",
)

# Leaf units: which units each may import (besides itself), and which units may import it (None: anyone).
LEAF_IMPORTS: dict[str, frozenset[str]] = {
    "root": frozenset(),
    "errors": frozenset(),
    "geo": frozenset({"errors"}),
    "plots": frozenset(),
}
LEAF_USERS: dict[str, frozenset[str] | None] = {
    "root": None,
    "errors": None,
    "geo": None,
    "plots": frozenset({"pipeline", "sweep", "cli"}),
}

# Modules outside any subpackage: the package root (`__version__` only) is a leaf; `__main__` runs the CLI.
ROOT_MODULES: dict[str, str] = {PACKAGE: "root", f"{PACKAGE}.__main__": "cli"}

# Edges the layer order would allow but the architecture rules out (docs/architecture.md): the learner is
# vehicle- and broker-free (events reach MQTT through the pipeline), and the vehicle edge knows nothing of
# learning, envs or telemetry (its observers are callbacks).
FORBIDDEN_EDGES: dict[tuple[str, str], str] = {
    ("learn", "telemetry"): "the learner reports through callbacks; the pipeline publishes",
    ("learn", "sitl"): "the learner trains on World objects, never on processes",
    ("learn", "vehicles"): "the learner trains on World objects, never on links",
    ("vehicles", "envs"): "the vehicle edge implements the World protocol by shape, it needs no env code",
    ("vehicles", "telemetry"): "the live world takes an on_step observer; the pipeline publishes",
}


@dataclass(frozen=True)
class ExternalRule:
    """A third-party library that only `only_in` may import, or that `never_in` may not (module-name prefixes)."""

    library: str
    only_in: tuple[str, ...] = ()
    never_in: tuple[str, ...] = ()
    why: str = ""

    def forbids(self, module: str) -> bool:
        if self.only_in and not any(_under(module, p) for p in self.only_in):
            return True
        return any(_under(module, p) for p in self.never_in)


_PURE = tuple(f"{PACKAGE}.{u}" for u in ("sim", "envs", "learn", "mission", "safety"))
EXTERNAL_RULES: tuple[ExternalRule, ...] = (
    ExternalRule("mavsdk", only_in=(f"{PACKAGE}.vehicles.mavsdk_link",), why="only vehicles/mavsdk_link.py talks MAVSDK"),
    ExternalRule("aiomqtt", only_in=(f"{PACKAGE}.telemetry",), why="only telemetry/ talks MQTT"),
    *(ExternalRule(lib, never_in=_PURE, why="sim, envs, learn, mission and safety are vehicle- and broker-free")
      for lib in ("mavsdk", "pymavlink", "aiomqtt")),
    ExternalRule("torch", never_in=(f"{PACKAGE}.fly.policy",), why="the flight policy runs on numpy alone"),
    ExternalRule("ray", only_in=(f"{PACKAGE}.sweep",), why="only sweep/ talks to Ray"),
)


def _under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


@dataclass(frozen=True)
class Import:
    """One imported name: `source` imports `target` (a module of the tree, or a third-party top-level name)."""

    source: str
    target: str
    path: str  # relative to the root, with forward slashes
    line: int
    type_checking: bool
    internal: bool

    def where(self) -> str:
        tag = " [TYPE_CHECKING]" if self.type_checking else ""
        return f"{self.path}:{self.line}{tag}"


@dataclass
class Graph:
    modules: dict[str, str] = field(default_factory=dict)  # module name -> relative path
    imports: list[Import] = field(default_factory=list)

    def internal(self) -> list[Import]:
        return [i for i in self.imports if i.internal and i.source != i.target]

    def unit_edges(self) -> Counter[tuple[str, str]]:
        """(source unit, target unit) -> number of distinct module-to-module imports between them."""
        pairs = {(i.source, i.target) for i in self.internal()}
        counts: Counter[tuple[str, str]] = Counter()
        for s, t in pairs:
            us, ut = unit_of(s), unit_of(t)
            if us != ut:
                counts[(us, ut)] += 1
        return counts


def unit_of(module: str) -> str:
    if module in ROOT_MODULES:
        return ROOT_MODULES[module]
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


# --------------------------------------------------------------------------------------------- walking the tree


def build_graph(root: Path) -> Graph:
    """Every import of every module under `root/swarmctl`."""
    root = Path(root)
    graph = Graph()
    for path in sorted((root / PACKAGE).rglob("*.py")):
        rel = path.relative_to(root)
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        graph.modules[".".join(parts)] = rel.as_posix()
    for module, rel in graph.modules.items():
        tree = ast.parse((root / rel).read_text(encoding="utf-8"), filename=rel)
        is_pkg = rel.endswith("__init__.py")
        graph.imports.extend(_imports(tree, module, rel, is_pkg, graph.modules))
    return graph


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else None
            if name == "TYPE_CHECKING":
                for stmt in node.body:
                    lines.update(range(stmt.lineno, (stmt.end_lineno or stmt.lineno) + 1))
    return lines


def _imports(tree: ast.AST, module: str, rel: str, is_pkg: bool, modules: dict[str, str]) -> Iterable[Import]:
    tc_lines = _type_checking_lines(tree)
    package = module if is_pkg else module.rpartition(".")[0]

    def make(target: str, line: int) -> Import:
        internal = _under(target, PACKAGE)
        if internal:  # `import swarmctl.a.b.attr`-like names fall back to the longest known module
            while target not in modules and "." in target:
                target = target.rpartition(".")[0]
        else:
            target = target.split(".")[0]
        return Import(module, target, rel, line, line in tc_lines, internal)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield make(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")
                if node.level - 1 >= len(base_parts):
                    raise ValueError(f"{rel}:{node.lineno}: relative import goes above the top-level package")
                base = ".".join(base_parts[: len(base_parts) - (node.level - 1)])
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                yield make(sub if sub in modules else base, node.lineno)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                target = node.args[0].value
                if not target.startswith("."):
                    yield make(target, node.lineno)


# --------------------------------------------------------------------------------------------- the rules


def check_edge(source_unit: str, target_unit: str) -> str | None:
    """Why `source_unit` may not import `target_unit`, or None when it may."""
    s, t = source_unit, target_unit
    if s == t:
        return None
    for u in (s, t):
        if u not in LAYERS and u not in LEAF_IMPORTS:
            return f"`{u}` is in no layer: add it to LAYERS or LEAF_IMPORTS in tests/import_graph.py"
    if s in LEAF_IMPORTS:
        allowed = LEAF_IMPORTS[s]
        if t not in allowed:
            what = ", ".join(sorted(allowed)) if allowed else f"nothing from {PACKAGE}"
            return f"leaf `{s}` may import {what}"
        return None
    if t in LEAF_IMPORTS:
        users = LEAF_USERS[t]
        if users is not None and s not in users:
            return f"leaf `{t}` may be imported only by {', '.join(sorted(users))}"
        return None
    if LAYERS.index(t) > LAYERS.index(s):
        return f"`{t}` is above `{s}`"
    if (s, t) in FORBIDDEN_EDGES:
        return f"`{s}` never imports `{t}`: {FORBIDDEN_EDGES[(s, t)]}"
    return None


def layer_violations(graph: Graph) -> list[str]:
    out = []
    for module, rel in graph.modules.items():
        u = unit_of(module)
        if u not in LAYERS and u not in LEAF_IMPORTS:
            out.append(f"{rel}: {module} is in unit `{u}`, which is in no layer: add it to tests/import_graph.py")
    for imp in graph.internal():
        s, t = unit_of(imp.source), unit_of(imp.target)
        why = check_edge(s, t)
        if why:
            out.append(f"{imp.where()}: {imp.source} -> {imp.target} ({s} -> {t}): {why}")
    return sorted(set(out))


def external_violations(graph: Graph) -> list[str]:
    out = []
    for imp in graph.imports:
        if imp.internal:
            continue
        whys = [r.why for r in EXTERNAL_RULES if r.library == imp.target and r.forbids(imp.source)]
        if whys:
            out.append(f"{imp.where()}: {imp.source} imports {imp.target}: {'; '.join(dict.fromkeys(whys))}")
    return sorted(set(out))


def _sccs(nodes: Iterable[str], edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    result: list[list[str]] = []
    counter = 0
    for start in sorted(nodes):
        if start in index:
            continue
        work = [(start, iter(sorted(edges.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        result.append(sorted(comp))
    return sorted(result)


def _shortest_cycle(start: str, edges: dict[str, set[str]], members: set[str]) -> list[str]:
    """The shortest path start -> ... -> start inside `members` (BFS)."""
    prev: dict[str, str] = {}
    frontier = [start]
    seen = {start}
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(edges.get(v, ())):
                if w not in members:
                    continue
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [*reversed(path), start]
                if w not in seen:
                    seen.add(w)
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return [start]


def _cycles(imports: list[Import], key) -> list[str]:
    """One message per strongly connected component of the graph `key` maps imports onto, with the shortest
    cycle through each member and a witness import (file:line) for every hop."""
    edges: dict[str, set[str]] = defaultdict(set)
    witness: dict[tuple[str, str], Import] = {}
    for imp in sorted(imports, key=lambda i: (i.path, i.line)):
        a, b = key(imp.source), key(imp.target)
        if a != b:
            edges[a].add(b)
            witness.setdefault((a, b), imp)
    nodes = set(edges) | {b for bs in edges.values() for b in bs}
    out = []
    for comp in _sccs(nodes, edges):
        cycles = {}
        for m in comp:
            c = _shortest_cycle(m, edges, set(comp))
            i = c.index(min(c[:-1]))  # rotate so the same cycle prints once
            rot = tuple(c[i:-1] + c[:i] + [c[i]])
            cycles[rot] = None
        lines = [f"cycle among {{{', '.join(comp)}}}:"]
        for c in cycles:
            hops = "; ".join(f"{a} -> {b} at {witness[(a, b)].where()}" for a, b in zip(c, c[1:], strict=False))
            lines.append(f"    {' -> '.join(c)}  ({hops})")
        out.append("\n".join(lines))
    return out


def module_cycles(graph: Graph) -> list[str]:
    return _cycles(graph.internal(), lambda m: m)


def unit_cycles(graph: Graph) -> list[str]:
    return _cycles(graph.internal(), unit_of)


def all_violations(root: Path) -> dict[str, list[str]]:
    graph = build_graph(root)
    return {
        "imports against the layer direction": layer_violations(graph),
        "forbidden third-party imports": external_violations(graph),
        "cycles between subpackages": unit_cycles(graph),
        "cycles between modules": module_cycles(graph),
    }


PNG_METADATA_KEY = "swarmctl-unit-edges"


def edge_stamp(edges: Iterable[tuple[str, str]]) -> str:
    """The set of unit edges (without counts) that docs/gen_layers.py stamps into docs/img/layers.png."""
    return json.dumps(sorted([s, t] for s, t in edges))


def report(violations: dict[str, list[str]]) -> str:
    parts = []
    for title, items in violations.items():
        if items:
            parts.append(f"{title} ({len(items)}):\n" + "\n".join(f"  {v}" for v in items))
    return "\n\n".join(parts)

