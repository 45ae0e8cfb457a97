"""The shape of the house, read from the source with ``ast``: the import graph of ``efn_jax`` and ``envs`` has no
circle, the library imports no CLI and no bench script, only the learner registry and the config compare a
learner's name, and no library file outgrows 600 lines. Also the registry against the config's learner list."""
import ast
import pathlib

import pytest

from efn_jax import config as config_lib
from efn_jax import learners

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("efn_jax", "envs")
MAX_LINES = 600
BASELINE_NAMES = {name for name in config_lib.LEARNERS if name != learners.MAIN}
# the modules allowed to compare a learner's name: the registry and the config (the package, any of its modules)
REGISTRY_MODULE, CONFIG_PACKAGE = "efn_jax.learners", "efn_jax.config"


def _modules() -> dict[str, pathlib.Path]:
    found = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


MODULES = _modules()
TREES = {name: ast.parse(path.read_text()) for name, path in MODULES.items()}


def _imported(name: str, tree: ast.AST) -> set[str]:
    """The modules ``name`` imports; ``from pkg import mod`` counts as an import of ``pkg.mod`` alone."""
    is_package = MODULES[name].name == "__init__.py"
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = name.split(".") if is_package else name.split(".")[:-1]
                parts = parts[:len(parts) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            subs = [f"{base}.{alias.name}" for alias in node.names]
            out.update(s for s in subs if s in MODULES)
            if any(s not in MODULES for s in subs):
                out.add(base)
    return out - {name}


def _graph() -> dict[str, set[str]]:
    return {name: {m for m in _imported(name, tree) if m in MODULES} for name, tree in TREES.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_cycle_finder_sees_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_import_graph_has_no_circle():
    assert _cycles(_graph()) == []


def test_library_imports_no_cli_bench_or_envs():
    graph = {name: _imported(name, tree) for name, tree in TREES.items()}
    bad = {name: sorted(m for m in deps if m.split(".")[0] in ("train", "eval", "bench", "tests")
                        or (name.startswith("efn_jax") and m.split(".")[0] == "envs"))
           for name, deps in graph.items()}
    assert {k: v for k, v in bad.items() if v} == {}


def _mentions_learner(node: ast.AST) -> bool:
    """Whether an expression reads a learner's name: ``<x>.learner``, a name ``learner``, or a baseline's name."""
    for sub in ast.walk(node):
        if isinstance(sub, ast.Attribute) and sub.attr == "learner":
            return True
        if isinstance(sub, ast.Name) and sub.id == "learner":
            return True
        if isinstance(sub, ast.Constant) and sub.value in BASELINE_NAMES:
            return True
    return False


def _name_comparisons(tree: ast.AST) -> list[int]:
    return [node.lineno for node in ast.walk(tree) if isinstance(node, ast.Compare)
            and any(isinstance(op, (ast.Eq, ast.NotEq, ast.In, ast.NotIn)) for op in node.ops)
            and any(_mentions_learner(side) for side in [node.left, *node.comparators])]


def test_name_comparison_finder_sees_the_forms_it_counts():
    found = _name_comparisons(ast.parse('a = cfg.method.learner == "efn"\nb = x in ("r2a", "gcttt")\n'
                                        'c = m == "efn"\nd = learner != name\n'))
    assert found == [1, 2, 4]


def test_only_the_registry_and_the_config_compare_a_learner_name():
    comparing = {name: lines for name, tree in TREES.items() if (lines := _name_comparisons(tree))}
    owners = {name for name in comparing if name == REGISTRY_MODULE or name.split(".")[:2] == CONFIG_PACKAGE.split(".")}
    assert set(comparing) - owners == set(), comparing
    assert len(comparing) <= 2, comparing


@pytest.mark.parametrize("name", sorted(MODULES))
def test_library_files_stay_short(name):
    lines = len(MODULES[name].read_text().splitlines())
    assert lines <= MAX_LINES, f"{MODULES[name]}: {lines} lines"


def test_registry_holds_every_configured_learner():
    assert tuple(learners.REGISTRY) == config_lib.LEARNERS
    assert learners.BASELINES == tuple(n for n in config_lib.LEARNERS if n != learners.MAIN)
    for name, learner in learners.REGISTRY.items():
        assert learner.name == name and callable(learner.context) and callable(learner.frozen)
    with pytest.raises(ValueError, match="unknown learner 'nope'; valid: efn, resact, r2a, gcttt"):
        learners.get("nope")


def test_each_learner_reads_what_its_config_inputs_declare():
    for name in config_lib.LEARNERS:
        config = config_lib.with_learner(config_lib.smoke(), name)
        inputs = config.method.inputs
        assert inputs.retrieval == (name == learners.MAIN)
        assert inputs.retrieval <= inputs.row_slots  # EFN's retrieved row sits in the row slots
        assert not (inputs.prev_frame and not inputs.row_slots)  # ResAct's F_t - F_{t-1} sits there too
        assert isinstance(inputs.reads, str) and inputs.reads
