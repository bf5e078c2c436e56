"""The shape of the package (docs/architecture.md): rooms depend on lower rooms only, the synthetic-scene
generator is a producer of data that no stage, trainer or model imports, and imports sit at the top of
modules (optional extras are imported where they are used, through dynadepth.extras.require)."""

from __future__ import annotations

import ast
import itertools
import re
from pathlib import Path

import dynadepth

PACKAGE = Path(dynadepth.__file__).parent

LAYERS = {
    0: {"io", "geometry", "metrics", "extras", "progress", "runtime", "config", "losses", "engine"},
    1: {"model", "synthetic"},
    2: {"prepare"},
    3: {"optimize"},
    4: {"stages"},
    5: {"pipeline"},
    6: {"evaluate", "viz", "export", "apps", "batch", "doctor"},
    7: {"cli"},
}
LAYER = {room: level for level, rooms in LAYERS.items() for room in rooms}


def _imports() -> list[tuple[str, str, bool]]:
    """(importing module, imported dynadepth module, at the module's top level) for every import."""
    out = []
    for path in PACKAGE.rglob("*.py"):
        module = ".".join(("dynadepth", *path.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__")
        tree = ast.parse(path.read_text())
        top = {id(node) for node in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("dynadepth"):
                targets = ([f"dynadepth.{a.name}" for a in node.names] if node.module == "dynadepth"
                           else [node.module])
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.startswith("dynadepth")]
            else:
                continue
            out += [(module, target, id(node) in top) for target in targets]
    return out


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "dynadepth"


def test_every_room_has_a_layer():
    rooms = {_room(m) for m, _, _ in _imports()} - {"dynadepth", "__main__"}
    assert rooms <= set(LAYER), f"rooms without a layer: {sorted(rooms - set(LAYER))}"


def test_dependencies_point_one_way():
    edges = {(_room(a), _room(b)) for a, b, _ in _imports()} - {(r, r) for r in LAYER}
    edges = {(a, b) for a, b in edges if a in LAYER and b in LAYER}
    upward = sorted((a, b) for a, b in edges if LAYER[b] > LAYER[a])
    assert not upward, f"rooms importing from a higher room: {upward}"
    # within a layer too: no two rooms import each other, through any path
    reach = {r: {b for a, b in edges if a == r} for r in LAYER}
    for _ in range(len(LAYER)):
        for r in reach:
            reach[r] |= set(itertools.chain.from_iterable(reach[s] for s in reach[r]))
    assert not [r for r in reach if r in reach[r]], "a cycle between rooms"


def test_nothing_that_runs_on_footage_imports_the_synthetic_scenes():
    forbidden = sorted((a, b) for a, b, _ in _imports() if _room(b) == "synthetic"
                       and _room(a) in ("prepare", "optimize", "model", "stages", "pipeline", "metrics"))
    assert not forbidden, forbidden


def test_imports_are_at_the_top():
    local = sorted({(a, b) for a, b, top in _imports() if not top})
    assert not local, f"function-local imports: {local}"


def test_no_stage_imports_another_stage():
    """A stage module is glue: what two stages share lives in prepare/ (or stages/base.py), so that a stage
    can be changed or replaced without reading the others."""
    crossing = sorted((a, b) for a, b, _ in _imports() if _room(a) == "stages" and _room(b) == "stages"
                      and a != b and b not in ("dynadepth.stages", "dynadepth.stages.base"))
    assert not crossing, crossing


def test_library_messages_name_options_not_flags():
    """Errors, log lines and the extras' needs outside the CLI name an option as `name=value` (what a Python
    caller passes; the CLI shows the flag): no ``--flag`` but inside a backticked shell command."""
    flag = re.compile(r"--[a-z]")
    command = re.compile(r"`[^`]*`")
    found = []
    for path in PACKAGE.rglob("*.py"):
        if path.relative_to(PACKAGE).parts[0] == "cli":
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            message = None
            if isinstance(node, ast.Raise) and node.exc is not None:
                message = node.exc
            elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and \
                    node.func.attr in ("debug", "info", "warning", "error") and \
                    isinstance(node.func.value, ast.Name) and node.func.value.id == "log":
                message = node
            if message is None:
                continue
            inner = {id(v) for part in ast.walk(message) if isinstance(part, ast.JoinedStr) for v in part.values}
            for part in ast.walk(message):
                if id(part) in inner:
                    continue
                if isinstance(part, ast.JoinedStr):  # an f-string: its literal parts, a placeholder between
                    text = "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in part.values)
                elif isinstance(part, ast.Constant) and isinstance(part.value, str):
                    text = part.value
                else:
                    continue
                if flag.search(command.sub("", text)):
                    found.append(f"{path.relative_to(PACKAGE)}:{part.lineno}: {text[:60]!r}")
    assert not found, "\n".join(found)
