"""The package's stages import only the stages below them, and no two modules import each
other (directly or round a cycle). Read from the source (every import, also those inside
functions), so a lazy import cannot hide a cycle."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "goalgrasp_data"

#: stages from the bottom up: each may import those before it, never those after it. ``review``,
#: ``xarm`` and ``label`` are side by side (none imports another); ``cli`` sits on top. ``safe_read``
#: (reading files we are handed) and ``outputs`` (the one ``--out`` rule) sit just above ``errors``.
ORDER = [
    ["errors", "resources", "provenance", "atomic_io"], ["safe_read", "outputs"], ["config_io"], ["schemas"],
    ["geometry"], ["scene"], ["synth"],
    ["rcv"], ["grasp"], ["physics"], ["dataset"], ["review", "xarm", "label"], ["cli"],
]
LEVEL = {stage: i for i, group in enumerate(ORDER) for stage in group}


def _imports() -> dict[str, set[str]]:
    """module name -> the package modules it imports (``from goalgrasp_data.x import y`` counts
    ``goalgrasp_data.x``)."""
    out = {}
    for f in PKG.rglob("*.py"):
        rel = f.relative_to(PKG.parent).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("goalgrasp_data."):
                deps.add(node.module)
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("goalgrasp_data.")}
        out[name] = deps
    return out


def _stage(module: str) -> str:
    return module.split(".")[1]


def test_every_stage_is_known():
    stages = {_stage(m) for m in _imports() if m.count(".") >= 1}
    assert stages <= set(LEVEL) | {"models"}, f"stages not in ORDER: {stages - set(LEVEL)}"


def test_stages_import_only_stages_below():
    bad = []
    for mod, deps in _imports().items():
        if mod.count(".") < 1 or _stage(mod) not in LEVEL:
            continue
        for d in deps:
            s, t = _stage(mod), _stage(d)
            if t in LEVEL and s != t and LEVEL[t] >= LEVEL[s]:
                bad.append(f"{mod} imports {d} ({t} is not below {s})")
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycles_between_modules():
    imports = _imports()
    graph = {m: {d for d in deps if d in imports} for m, deps in imports.items()}
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if d == m or d.startswith(m + "."):         # a package importing its own submodule
                continue
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, "\n".join(cycles)


@pytest.mark.parametrize("name", ["table_from_cam_of", "object_points_table", "MIN_VISIBLE_POINTS"])
def test_box_sources_still_offer_the_moved_helpers(name):
    """``grasp.sources`` re-exports what moved down to ``scene.points`` (user scripts import it)."""
    import goalgrasp_data.grasp.sources as sources
    import goalgrasp_data.scene.points as points

    assert getattr(sources, name) is getattr(points, name)
