"""The size of the render's centre: no class in addon/blender/ grows back into the whole render.

Issue "One film" set the bounds: no class there over 300 lines or with more than 25 attributes
(``self.x = ...`` anywhere in its body), and no delegation through ``__getattr__``.  Read from
the source with ``ast``; nothing is imported.
"""
from __future__ import annotations

import ast
from pathlib import Path

ADDON = Path(__file__).resolve().parents[2] / "addon"
MAX_LINES, MAX_ATTRIBUTES = 300, 25


def _classes(root: Path):
    for path in sorted(root.rglob("*.py")):
        if "wheels" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ClassDef):
                yield path.relative_to(ADDON.parent), node


def _attributes(cls: ast.ClassDef) -> set:
    return {n.attr for n in ast.walk(cls) if isinstance(n, ast.Attribute) and isinstance(n.ctx, ast.Store)
            and isinstance(n.value, ast.Name) and n.value.id == "self"}


def test_the_attribute_counter_sees_every_assignment_form():
    cls = ast.parse("class A:\n def f(self):\n  self.a = 1\n  self.b, self.c = 2, 3\n  self.d: int = 4\n"
                    "  self.a += 1\n  x = self.e\n").body[0]
    assert _attributes(cls) == {"a", "b", "c", "d"}


def test_no_class_in_the_blender_side_is_over_the_bounds():
    over = [f"{path}:{cls.lineno} {cls.name}: {cls.end_lineno - cls.lineno + 1} lines, "
            f"{len(_attributes(cls))} attributes"
            for path, cls in _classes(ADDON / "blender")
            if cls.end_lineno - cls.lineno + 1 > MAX_LINES or len(_attributes(cls)) > MAX_ATTRIBUTES]
    assert over == [], f"over {MAX_LINES} lines or {MAX_ATTRIBUTES} attributes:\n" + "\n".join(over)


def test_no_class_delegates_through_getattr():
    found = [f"{path}:{f.lineno} {cls.name}.__getattr__" for path, cls in _classes(ADDON)
             for f in cls.body if isinstance(f, ast.FunctionDef) and f.name == "__getattr__"]
    assert found == []
