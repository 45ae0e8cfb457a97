"""The shape of the house, read from the source with ``ast``.

* Layers: every module of ``efn_jax`` sits in one layer of ``LAYERS`` and imports only its own layer and the layers
  below it; the import graph of ``efn_jax`` and ``envs`` has no circle; the library imports no CLI, bench script or
  env.
* Learners: no module outside ``efn_jax/learners/`` compares a learner's name or indexes by one (string literals
  of registered learner names stand only there and in the registry's config, ``efn_jax/config/learners.py``), and
  no baseline's model code lives outside ``efn_jax/learners/``.
* Size: no file of ``efn_jax`` or ``envs`` over ``MAX_LINES`` lines, no function over ``MAX_FUNCTION_LINES``, no
  line wider than ``MAX_LINE``.
* The README's Python examples import what they name.
Also the registry against the config's learner list."""
import ast
import pathlib
import re
import types

import pytest

from efn_jax import config as config_lib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("efn_jax", "envs")
CLIS = ("train", "eval")
MAX_LINES = 500
MAX_FUNCTION_LINES = 60
MAX_LINE = 120  # characters
LEARNER_NAMES = frozenset(config_lib.LEARNERS)
BASELINE_NAMES = LEARNER_NAMES - {config_lib.LEARNERS[0]}  # the main learner comes first
# where a learner's name may stand: the learners' package and the registry's config
LEARNERS_PACKAGE, REGISTRY_CONFIG = "efn_jax.learners", "efn_jax.config.learners"
# efn_jax's layers, bottom up; a module of one imports only from its own layer and those below it. The base layer is
# the package's direct modules and its config; every other layer is the subpackage of its name.
LAYERS = ("base", "memory", "retrieval", "learning", "learners", "running", "evaluation")
BASE_MODULES = ("efn_jax.config", "efn_jax.errors", "efn_jax.interface", "efn_jax.metrics")


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, pathlib.Path]:
    return {_module_name(path): path for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))}


MODULES = _modules()
TREES = {name: ast.parse(path.read_text()) for name, path in MODULES.items()}
CLI_TREES = {name: ast.parse((ROOT / f"{name}.py").read_text()) for name in CLIS}


def _imported(name: str, tree: ast.AST) -> set[str]:
    """The modules ``name`` imports; ``from pkg import mod`` counts as an import of ``pkg.mod`` alone."""
    is_package = name in MODULES and MODULES[name].name == "__init__.py"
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


# ----------------------------------------------------------------------------------------------- layers
def layer_of(module: str) -> str | None:
    """The layer of an ``efn_jax`` module (None: the package itself, which re-exports the public API; or a module of
    no layer)."""
    if module == "efn_jax":
        return None
    if any(module == base or module.startswith(base + ".") for base in BASE_MODULES):
        return "base"
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in LAYERS) else None


def test_the_package_declares_these_layers():
    import efn_jax

    assert efn_jax.LAYERS == LAYERS and tuple(f"efn_jax.{m}" for m in efn_jax.BASE) == BASE_MODULES


def test_layer_of_reads_the_module_path():
    assert layer_of("efn_jax.config.sections") == "base" and layer_of("efn_jax.errors") == "base"
    assert layer_of("efn_jax.memory") == "memory" and layer_of("efn_jax.running.trainer") == "running"
    assert layer_of("efn_jax.bank") is None and layer_of("efn_jax") is None


def test_every_library_module_sits_in_a_layer():
    homeless = sorted(m for m in MODULES if m.startswith("efn_jax.") and layer_of(m) not in LAYERS)
    assert homeless == []


def upward_imports(graph: dict[str, set[str]]) -> dict[str, list[str]]:
    """{module: the efn_jax modules it imports from a layer above its own (or from the package's face)}."""
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    found = {}
    for module, deps in graph.items():
        if not module.startswith("efn_jax.") or layer_of(module) not in rank:
            continue
        up = sorted(d for d in deps if d.startswith("efn_jax") and
                    (layer_of(d) not in rank or rank[layer_of(d)] > rank[layer_of(module)]))
        if up:
            found[module] = up
    return found


def test_upward_import_finder_sees_one():
    graph = {"efn_jax.memory.bank": {"efn_jax.retrieval.retrieval", "efn_jax.errors"},
             "efn_jax.running.trainer": {"efn_jax.learning.sac"}, "efn_jax.learning.act": {"efn_jax"}}
    assert upward_imports(graph) == {"efn_jax.memory.bank": ["efn_jax.retrieval.retrieval"],
                                     "efn_jax.learning.act": ["efn_jax"]}


def test_each_layer_imports_only_the_layers_below_it():
    graph = {name: _imported(name, tree) for name, tree in TREES.items()}
    assert upward_imports(graph) == {}


def _readme_examples() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def _attribute_chains(tree: ast.AST, roots: set[str]) -> set[tuple[str, ...]]:
    """Every ``root.a.b`` the code reads, for the names its imports bind."""
    chains = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            parts, sub = [], node
            while isinstance(sub, ast.Attribute):
                parts.append(sub.attr)
                sub = sub.value
            if isinstance(sub, ast.Name) and sub.id in roots:
                chains.add((sub.id, *reversed(parts)))
    return chains


def test_the_readme_imports_what_it_names():
    """Each Python example's imports run, and every ``module.name`` it reads from them exists (the examples
    themselves train and load runs, which the suite's other tests cover)."""
    examples = _readme_examples()
    assert examples
    for code in examples:
        tree = ast.parse(code)
        imports = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
        scope: dict = {}
        exec(compile(ast.Module(body=imports, type_ignores=[]), "README.md", "exec"), scope)
        bound = {alias.asname or alias.name.split(".")[0] for n in imports for alias in n.names}
        for root, *attrs in sorted(_attribute_chains(tree, bound)):
            value = scope[root]
            for attr in attrs:
                if not isinstance(value, types.ModuleType):
                    break  # an attribute of a class or a function: what the tests of that module check
                assert hasattr(value, attr), f"README.md reads {root}.{'.'.join(attrs)}: no {attr!r}"
                value = getattr(value, attr)


# ----------------------------------------------------------------------------------------------- learners
def _outside_learners(module: str) -> bool:
    return not (module == LEARNERS_PACKAGE or module.startswith(LEARNERS_PACKAGE + ".") or module == REGISTRY_CONFIG)


def _checked_trees() -> dict[str, ast.AST]:
    """The library, the envs and the command lines, less the learners' package and the registry's config."""
    return {name: tree for name, tree in {**TREES, **CLI_TREES}.items() if _outside_learners(name)}


def name_literals(tree: ast.AST) -> list[int]:
    """The lines of string literals that are a registered learner's name (a comparison with one, a key, an index)."""
    return sorted({node.lineno for node in ast.walk(tree)
                   if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in LEARNER_NAMES})


def _reads_learner(node: ast.AST) -> bool:
    """Whether an expression reads a learner's name: ``<x>.learner`` or a name ``learner``."""
    return any(isinstance(sub, ast.Attribute) and sub.attr == "learner" or isinstance(sub, ast.Name)
               and sub.id == "learner" for sub in ast.walk(node))


def name_comparisons(tree: ast.AST) -> list[int]:
    """The lines that compare a learner's name (``config.method.learner == x``, ``learner in names``)."""
    return [node.lineno for node in ast.walk(tree) if isinstance(node, ast.Compare)
            and any(isinstance(op, (ast.Eq, ast.NotEq, ast.In, ast.NotIn)) for op in node.ops)
            and any(_reads_learner(side) for side in [node.left, *node.comparators])]


def test_the_name_finders_see_the_forms_they_count():
    tree = ast.parse('a = cfg.method.learner == x\nb = x in ("r2a", "gcttt")\nc = rows["efn"]\n'
                     'd = learner != name\ne = "the efn row"\nf = dict(resact=1)\n')
    assert name_comparisons(tree) == [1, 4]
    assert name_literals(tree) == [2, 3]


def test_no_module_outside_the_learners_names_a_learner():
    literals = {name: lines for name, tree in _checked_trees().items() if (lines := name_literals(tree))}
    comparing = {name: lines for name, tree in _checked_trees().items() if (lines := name_comparisons(tree))}
    assert literals == {}, "learner names as string literals"
    assert comparing == {}, "comparisons of a learner's name"


def _baseline_word(name: str) -> bool:
    return any(learner in name.lower().replace("-", "") for learner in BASELINE_NAMES)


def test_no_baseline_model_code_outside_the_learners():
    """A baseline's code (its context, its networks, its test-time training) is its module in efn_jax/learners/:
    no other module is named for one or defines a function or class named for one (its config section,
    ``R2AConfig``, is the registry's config)."""
    named = sorted(m for m in MODULES if _outside_learners(m) and _baseline_word(m.split(".")[-1]))
    defined = sorted(f"{m}.{node.name}" for m, tree in _checked_trees().items() for node in ast.walk(tree)
                     if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
                     and _baseline_word(node.name))
    assert named == [] and defined == []


# ----------------------------------------------------------------------------------------------- size
@pytest.mark.parametrize("name", sorted(MODULES))
def test_library_files_stay_short(name):
    lines = len(MODULES[name].read_text().splitlines())
    assert lines <= MAX_LINES, f"{MODULES[name]}: {lines} lines"


def test_no_line_outgrows_the_width():
    wide = {name: [i + 1 for i, line in enumerate(path.read_text().splitlines()) if len(line) > MAX_LINE]
            for name, path in {**MODULES, **{name: ROOT / f"{name}.py" for name in CLIS}}.items()}
    assert {name: lines for name, lines in wide.items() if lines} == {}


def long_functions(tree: ast.AST, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    return [f"{node.name} ({node.end_lineno - node.lineno + 1} lines)" for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= limit]


def test_no_function_outgrows_sixty_lines():
    long = {name: found for name, tree in {**TREES, **CLI_TREES}.items() if (found := long_functions(tree))}
    assert long == {}


# ----------------------------------------------------------------------------------------------- the registry
def test_registry_holds_every_configured_learner():
    from efn_jax import learners

    assert tuple(learners.SHIPPED) == config_lib.LEARNERS
    assert learners.baselines()[:len(config_lib.LEARNERS) - 1] == tuple(config_lib.LEARNERS[1:])
    for name, learner in learners.registry().items():
        assert learner.name == name and callable(learner.context) and callable(learner.frozen)
    with pytest.raises(ValueError, match="unknown learner 'nope'; valid: efn, resact, r2a, gcttt"):
        learners.get("nope")


def test_each_learner_reads_what_its_config_inputs_declare():
    for name in config_lib.LEARNERS:
        config = config_lib.with_learner(config_lib.smoke(), name)
        inputs, declared = config.method.inputs, config_lib.declaration(name)
        assert inputs.retrieval == declared.retrieves  # every decision of a retrieving policy reads a row
        assert inputs.retrieval <= inputs.row_slots  # EFN's retrieved row sits in the row slots
        assert not (inputs.prev_frame and not inputs.row_slots)  # ResAct's F_t - F_{t-1} sits there too
        assert isinstance(inputs.reads, str) and inputs.reads
