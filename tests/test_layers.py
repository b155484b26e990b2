"""The import structure of vlndist, actors and learner: no import cycle between modules, and no import that
goes up the layer order below. Every import counts, at the top of a module or inside a function, because
either kind ties the two modules together. ``if TYPE_CHECKING:`` imports are left out (they never run).

Layers, lowest first (a module may import its own layer and those below; a module's layer is that of the
longest prefix listed):

0. ``vlndist`` (the package itself), ``vlndist.data``: formats, scans, episodes, features, the synthetic world
1. ``vlndist.env.tree``: the trajectory tree, below the metrics that score it
2. ``vlndist.metrics``: the standard metrics and the papers' analyses; ``vlndist.plots``: the pictures (of
   trajectory trees; the Gymnasium env renders with them)
3. ``vlndist.env``: BatchEnv, the Gymnasium env, the world
4. ``vlndist.models``, ``vlndist.algos``, ``vlndist.replay``, ``vlndist.baselines`` and the
   scoring core of evaluation (``vlndist.eval.scoring``, ``.runner``, ``.report``)
5. ``actors``, ``vlndist.eval.actor``, ``vlndist.serve``, ``vlndist.agent``: what acts with a policy (rollout
   workers, the evaluator actor, the server, the Python agent on the Gymnasium env)
6. ``learner``: the training loop and its transports
7. ``vlndist.eval`` (the rest: the command, policy evaluation, analyses), ``vlndist.cli``, ``vlndist.__main__``
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vlndist", "actors", "learner")
LAYERS = [
    ("vlndist", "vlndist.data"),
    ("vlndist.env.tree",),
    ("vlndist.metrics", "vlndist.plots"),
    ("vlndist.env",),
    ("vlndist.models", "vlndist.algos", "vlndist.replay", "vlndist.baselines", "vlndist.eval.scoring",
     "vlndist.eval.runner", "vlndist.eval.report"),
    ("actors", "vlndist.eval.actor", "vlndist.serve", "vlndist.agent"),
    ("learner",),
    ("vlndist.eval", "vlndist.cli", "vlndist.__main__"),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _type_checking_block(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules ``name`` imports (``from pkg import mod`` counts as importing ``pkg.mod``)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    skip = {id(n) for block in ast.walk(tree) if _type_checking_block(block) for n in ast.walk(block)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # ``import a.b.c`` of a function or class: the module that holds it
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports_of(name, path, known) for name, path in mods.items()}


def layer_of(name: str) -> int:
    best, layer = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and len(p) > best:
                best, layer = len(p), i
    assert layer is not None, f"module {name} is in no layer: add it to LAYERS"
    return layer


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (a list of modules, first == last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_the_walk_sees_the_projects_imports():
    graph = import_graph()
    assert "learner.loop" in graph["learner.local"] and "vlndist.algos.registry" in graph["learner.config"]
    assert "actors.rollout" in graph["actors.remote"]  # a relative import, resolved
    assert "vlndist.metrics" in graph["vlndist.env.batch"]  # ``from .. import metrics as M``


def test_no_import_cycle_between_modules():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_import_goes_up_the_layers():
    graph = import_graph()
    upward = sorted(f"{a} (layer {layer_of(a)}) imports {b} (layer {layer_of(b)})"
                    for a, targets in graph.items() for b in targets if layer_of(b) > layer_of(a))
    assert not upward, "imports up the layer order:\n" + "\n".join(upward)


def test_the_checks_fail_on_a_cycle_and_on_an_upward_import():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    assert layer_of("vlndist.env.tree") < layer_of("vlndist.metrics") < layer_of("vlndist.env.batch")
    assert layer_of("vlndist.eval.runner") < layer_of("actors.remote") < layer_of("learner.loop")
    assert layer_of("learner.loop") < layer_of("vlndist.eval.command")
