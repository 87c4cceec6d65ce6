"""The import graph of deviloc_jax has no circle: every import statement, at module level or
inside a function (a lazy import closes a circle as surely), read from the source with ast.
Registries that name modules in strings for importlib (cli.COMMANDS, bench.BENCHES,
crosscheck.FIXTURES) are not import statements and are not counted."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# package -> folder (pyproject's package-dir: train/ and eval/ install as deviloc_jax.train / .eval)
PACKAGES = {"deviloc_jax": ROOT / "deviloc_jax", "deviloc_jax.train": ROOT / "train", "deviloc_jax.eval": ROOT / "eval"}


def modules() -> dict[str, Path]:
    """module name -> source file, for every module of the three package folders."""
    out = {}
    for pkg, folder in PACKAGES.items():
        for f in folder.rglob("*.py"):
            out[".".join((pkg,) + f.relative_to(folder).with_suffix("").parts).removesuffix(".__init__")] = f
    return out


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The deviloc_jax modules `name` imports (a `from M import X` of a submodule X counts as M.X)."""
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")[: len(name.split(".")) - node.level + (1 if is_pkg else 0)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            out |= {f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names}
    return {m for m in out if m in known and m != name}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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


def test_the_graph_is_read_from_every_module():
    mods = modules()
    assert {"deviloc_jax.localize", "deviloc_jax.datasets.evalset", "deviloc_jax.eval.runner",
            "deviloc_jax.train.step", "deviloc_jax.models.topicfm"} <= set(mods)
    graph = {n: imports(n, f, set(mods)) for n, f in mods.items()}
    assert "deviloc_jax.datasets" in graph["deviloc_jax.localize"]          # from .datasets import Query
    assert "deviloc_jax.localize" in graph["deviloc_jax.eval.runner"]       # absolute import
    assert "deviloc_jax.models.pin" in graph["deviloc_jax.weights"]         # an import inside a function


def test_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    mods = modules()
    graph = {n: imports(n, f, set(mods)) for n, f in mods.items()}
    assert cycles(graph) == []
