"""Module boundaries: no import cycle inside rgm_scene/ or kpconv/ (counting imports inside
functions too), and kpconv/ never imports rgm_scene/."""
import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(package: str) -> dict:
    """{module: set of modules of rgm_scene / kpconv it imports}, every import statement."""
    graph = {}
    for path in sorted((REPO / package).rglob("*.py")):
        name = _module_name(path)
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: resolve against this module's package
                    base = name.split(".")[: len(name.split(".")) - node.level + (path.name == "__init__.py")]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                deps.add(mod)
                deps.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import module`
        graph[name] = {d for d in deps if d.split(".")[0] in ("rgm_scene", "kpconv")}
    return {m: {d for d in ds if d != m and not m.startswith(d + ".")} for m, ds in graph.items()}


def find_cycle(graph: dict):
    """A list of modules forming a cycle, or None (depth-first search)."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == "open":
                return stack[stack.index(d):] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        stack.pop()
        state[m] = "done"
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_cycle_finder_finds_a_planted_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_import_cycle():
    for package in ("rgm_scene", "kpconv"):
        graph = import_graph(package)
        assert len(graph) > 5
        assert find_cycle(graph) is None, f"import cycle: {' -> '.join(find_cycle(graph))}"


def test_backbone_does_not_import_the_method():
    graph = import_graph("rgm_scene")
    assert "kpconv.fcn" in graph["rgm_scene.network"]  # the graph sees imports across packages
    assert "rgm_scene.pipeline" in graph["rgm_scene.benchmark.rows"]
    assert all(not d.startswith("rgm_scene") for deps in import_graph("kpconv").values() for d in deps)


def _closure(graph: dict, start: str) -> set:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(d for d in graph.get(m, ()) if d in graph)
    return seen


def test_registration_path_does_not_import_the_generator():
    """SynthMatch is data: the registration, benchmark and training modules read what it wrote and
    never import it (the CLI reaches it only inside ``synthmatch_main``)."""
    graph = import_graph("rgm_scene")
    assert "rgm_scene.synthmatch.room" in graph["rgm_scene.synthmatch.scene"]   # the graph sees the package
    for entry in ("rgm_scene.pipeline", "rgm_scene.benchmark", "rgm_scene.register", "rgm_scene.train",
                  "rgm_scene.checkpoint", "rgm_scene.data.threedmatch"):
        reached = _closure(graph, entry)
        assert not {m for m in reached if m.startswith("rgm_scene.synthmatch")}, entry
    assert not any(p.name.startswith("synth") for p in (REPO / "rgm_scene" / "data").iterdir())
