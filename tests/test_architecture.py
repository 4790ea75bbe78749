"""The package's import graph: no cycle, and no module imports from a layer above its own (ARCHITECTURE.md).
A static check of the source (ast), so it sees imports inside functions too and needs no MuJoCo."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "feelwm_jax"

# Bottom to top; a module may import its own layer and those below.
LAYERS = (
    ("base", ("feelwm_jax", "feelwm_jax.config", "feelwm_jax.schema", "feelwm_jax.geometry", "feelwm_jax.paths",
              "feelwm_jax.nn", "feelwm_jax.parallel", "feelwm_jax.stats", "feelwm_jax.batch",
              "feelwm_jax.similarity")),
    ("sim", ("feelwm_jax.sim",)),
    ("encoders", ("feelwm_jax.encoders",)),
    ("data", ("feelwm_jax.data",)),
    ("model", ("feelwm_jax.model", "feelwm_jax.candidates", "feelwm_jax.losses", "feelwm_jax.checkpoint",
               "feelwm_jax.train", "feelwm_jax.plan", "feelwm_jax.planner_model")),
    ("eval", ("feelwm_jax.eval",)),
    ("bench", ("feelwm_jax.bench",)),
    ("cli", ("feelwm_jax.cli",)),
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _layer(module: str) -> int:
    best = None
    for i, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if module == prefix or (prefix != "feelwm_jax" and module.startswith(prefix + ".")):
                if best is None or len(prefix) > best[1]:
                    best = (i, len(prefix))
    if best is None:
        raise AssertionError(f"{module} belongs to no layer: add it to LAYERS and ARCHITECTURE.md")
    return best[0]


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the package modules it imports (at the top or inside functions)."""
    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "feelwm_jax":
                for alias in node.names:  # `from feelwm_jax.x import y`: y may be a module
                    sub = f"{node.module}.{alias.name}"
                    deps.add(sub if sub in modules else node.module)
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.split(".")[0] == "feelwm_jax"}
        graph[name] = deps - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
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


def upward_edges(graph: dict[str, set[str]]) -> list[str]:
    return sorted(f"{a} ({LAYERS[_layer(a)][0]}) imports {b} ({LAYERS[_layer(b)][0]})"
                  for a, deps in graph.items() for b in deps if _layer(b) > _layer(a))


def test_no_import_cycle_and_no_upward_import():
    graph = import_graph(_modules())
    assert len(graph) > 50
    assert cycles(graph) == []
    assert upward_edges(graph) == []


def test_the_checks_catch_a_cycle_and_an_upward_edge():
    graph = {"feelwm_jax.sim.routes": {"feelwm_jax.sim.terrain"}, "feelwm_jax.sim.terrain": {"feelwm_jax.sim.routes"},
             "feelwm_jax.model": {"feelwm_jax.eval.metrics"}, "feelwm_jax.eval.metrics": set()}
    assert cycles(graph) == [["feelwm_jax.sim.routes", "feelwm_jax.sim.terrain"]]
    assert upward_edges(graph) == ["feelwm_jax.model (model) imports feelwm_jax.eval.metrics (eval)"]
    with pytest.raises(AssertionError, match="no layer"):
        _layer("feelwm_jax.somewhere_new")


def test_shared_names_have_one_owner():
    """The proprio channel lists and the failure kinds are written out in schema.py (one per robot), not copied."""
    owners = {"acc_x": [], "rollover": []}
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Tuple) and node.elts and all(isinstance(e, ast.Constant) for e in node.elts):
                values = [e.value for e in node.elts]
                for first in owners:
                    if values[:1] == [first] and len(values) > 3:
                        owners[first].append(name)
    assert {k: sorted(set(v)) for k, v in owners.items()} == {"acc_x": ["feelwm_jax.schema"],
                                                             "rollover": ["feelwm_jax.schema"]}


def test_argparse_only_in_the_cli():
    users = sorted(n for n, p in _modules().items()
                   if "argparse" in p.read_text() and not n.startswith("feelwm_jax.cli"))
    assert users == []
