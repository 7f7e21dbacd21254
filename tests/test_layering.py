"""The module graph: no import cycles, the planner knows nothing of occupancy, the action space nothing of
scenes (so the device-side code never pulls in trimesh), no private names imported across modules."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "magijax"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports() -> dict[str, set[tuple[str, str]]]:
    """module -> {(imported module, imported name or '')}, magijax modules only, relative imports resolved."""
    graph = {}
    for path in PACKAGE.rglob("*.py"):
        mod = module_name(path)
        pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        out = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                if base.startswith("magijax"):
                    for alias in node.names:
                        sub = f"{base}.{alias.name}"
                        is_module = (PACKAGE.parent / Path(*sub.split("."))).with_suffix(".py").is_file()
                        out.add((sub, "") if is_module else (base, alias.name))
            elif isinstance(node, ast.Import):
                out |= {(a.name, "") for a in node.names if a.name.startswith("magijax")}
        graph[mod] = out
    return graph


def test_no_cycles_and_the_layering_holds():
    graph = {m: {t for t, _ in deps if t != m} for m, deps in imports().items()}
    graph = {m: {t for t in deps if t in graph} for m, deps in graph.items()}
    graph.pop("magijax", None)  # the package only re-exports: it imports every module, which import none of it
    state = {}

    def visit(m, stack):
        state[m] = "open"
        for t in graph.get(m, ()):
            if state.get(t) == "open":
                raise AssertionError(f"import cycle: {' -> '.join(stack + [m, t])}")
            if t not in state:
                visit(t, stack + [m])
        state[m] = "done"

    for m in graph:
        if m not in state:
            visit(m, [])
    assert not any(t.startswith("magijax.occupancy") for t in graph["magijax.planner"])
    assert "magijax.scene" not in graph["magijax.actions"]


def test_no_private_names_cross_modules():
    bad = [(m, t, n) for m, deps in imports().items() for t, n in deps if n.startswith("_") and t != m]
    assert not bad, bad


def test_the_public_api_is_the_documented_names():
    import importlib

    importlib.import_module("magijax.explore")  # a submodule import must not replace the function of its name
    import magijax

    assert callable(magijax.explore) and magijax.explore.__module__ == "magijax.explore"
    assert set(magijax.__all__) >= {"Camera", "Gaussians", "render", "coverage_gain", "mark_observed", "beam_search",
                                    "load_scene", "capture_depth", "explore", "drone_grid"}
    assert all(hasattr(magijax, name) for name in magijax.__all__)
