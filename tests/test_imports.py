"""The import graph of deviloc_jax: every import statement, at module level or inside a function
(a lazy import closes a circle as surely), read from the source with ast, and the modules that
registries name in strings for importlib (cli.COMMANDS, cli.APP_BENCHES, bench.BENCHES,
crosscheck.FIXTURES: any string outside a docstring that spells a deviloc_jax module).

- No circle among the import statements (a registry naming its own submodules, which import
  the package back, is not a circle).
- The library/app line: nothing in deviloc_jax/ imports or names the apps (train/, eval/)
  except the one CLI entry that dispatches to them (`cli.py`).
- No arrow climbs back up: the localizer does not reach the dataset layer, nor the models the
  shipped weights, nor the library or the dataset layer the pipeline's assembly (`assembly`, which
  the apps and the crosscheck use), even through other modules."""
import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# package -> folder (pyproject's package-dir: train/ and eval/ install as deviloc_jax.train / .eval)
PACKAGES = {"deviloc_jax": ROOT / "deviloc_jax", "deviloc_jax.train": ROOT / "train", "deviloc_jax.eval": ROOT / "eval"}
APPS = ("deviloc_jax.train", "deviloc_jax.eval")
DISPATCHER = "deviloc_jax.cli"     # the one library module that names the apps
MODULE_PATH = re.compile(r"\bdeviloc_jax(?:\.\w+)+")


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


def named(name: str, path: Path, known: set[str]) -> set[str]:
    """The deviloc_jax modules that strings of `name` spell ("deviloc_jax.bench.core:cpa_3x2048",
    also inside f-strings), docstrings aside: the longest known module each one starts with."""
    tree = ast.parse(path.read_text())
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            for spelled in MODULE_PATH.findall(node.value):
                parts = spelled.split(".")
                prefixes = [".".join(parts[:k]) for k in range(len(parts), 0, -1)]
                out |= {next((p for p in prefixes if p in known), spelled)}
    return {m for m in out if m in known and m != name}


def is_app(module: str) -> bool:
    return any(module == a or module.startswith(a + ".") for a in APPS)


def reach(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module `start` reaches along the graph's arrows (itself excluded)."""
    seen, todo = set(), [start]
    while todo:
        for w in graph[todo.pop()] - seen:
            seen.add(w)
            todo.append(w)
    return seen - {start}


def full_graph() -> dict[str, set[str]]:
    """module -> the modules it imports or names in strings."""
    mods = modules()
    return {n: imports(n, f, set(mods)) | named(n, f, set(mods)) for n, f in mods.items()}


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
    assert "deviloc_jax.query" in graph["deviloc_jax.localize"]             # from .query import Query
    assert "deviloc_jax.runstore" in graph["deviloc_jax.eval.runner"]       # absolute import
    assert "deviloc_jax.models.pin" in graph["deviloc_jax.weights"]         # an import inside a function


def test_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    mods = modules()
    graph = {n: imports(n, f, set(mods)) for n, f in mods.items()}
    assert cycles(graph) == []


def test_registry_strings_are_read():
    mods = modules()
    strings = {n: named(n, mods[n], set(mods)) for n in ("deviloc_jax.cli", "deviloc_jax.bench",
                                                         "deviloc_jax.crosscheck")}
    assert {"deviloc_jax.eval.cli_evaluate", "deviloc_jax.train.cli", "deviloc_jax.train.bench",
            "deviloc_jax.eval.demo"} <= strings["deviloc_jax.cli"]          # COMMANDS, APP_BENCHES
    assert "deviloc_jax.bench.core" in strings["deviloc_jax.bench"]        # BENCHES ("module:function")
    assert "deviloc_jax.crosscheck.xfeat" in strings["deviloc_jax.crosscheck"]   # FIXTURES
    assert "deviloc_jax.eval" not in strings["deviloc_jax.cli"]            # the cli's docstring is prose


def test_named_reads_strings_not_docstrings(tmp_path):
    known = {"deviloc_jax.eval", "deviloc_jax.eval.runner", "deviloc_jax.bench"}
    src = tmp_path / "m.py"
    src.write_text('"""Calls deviloc_jax.bench."""\nX = {"a": "deviloc_jax.eval.runner:run_evaluation"}\n'
                   'Y = f"deviloc_jax.eval.{1}"\n')
    assert named("deviloc_jax.m", src, known) == {"deviloc_jax.eval.runner", "deviloc_jax.eval"}


def test_the_library_names_no_app_but_the_cli():
    graph = full_graph()
    assert is_app("deviloc_jax.eval.runner") and not is_app("deviloc_jax.evaluation")
    assert any(is_app(m) for m in graph[DISPATCHER])
    crossing = {n: sorted(m for m in out if is_app(m)) for n, out in graph.items() if not is_app(n) and n != DISPATCHER}
    assert {n: out for n, out in crossing.items() if out} == {}


def test_no_arrow_climbs_back_up():
    graph = full_graph()
    assert not {m for m in reach(graph, "deviloc_jax.localize") if m.split(".")[:2] == ["deviloc_jax", "datasets"]}
    climbing = {n: sorted(m for m in reach(graph, n) if m == "deviloc_jax.weights") for n in graph
                if n.startswith("deviloc_jax.models")}
    assert {n: out for n, out in climbing.items() if out} == {}
    assert reach({"a": {"b"}, "b": {"c"}, "c": set()}, "a") == {"b", "c"}


# the modules above the pipeline's assembly: the apps (is_app), the CLI and the tools that run whole pipelines
ABOVE_ASSEMBLY = ("deviloc_jax.cli", "deviloc_jax.crosscheck", "deviloc_jax.bench")


def test_only_the_apps_and_tools_reach_the_assembly():
    graph = full_graph()
    assert "deviloc_jax.assembly" in graph["deviloc_jax.eval.runner"]
    above = {n for n in graph if is_app(n) or any(n == a or n.startswith(a + ".") for a in ABOVE_ASSEMBLY)}
    below = {n: "deviloc_jax.assembly" in reach(graph, n) for n in graph if n not in above | {"deviloc_jax.assembly"}}
    assert sorted(n for n, reaches in below.items() if reaches) == []
