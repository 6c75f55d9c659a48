"""The import graph reads bottom-up (README "Layout"): a module imports only from its own layer or those
below, function-level imports included, and no package reaches another through importlib strings. And
every module has its test module where the tree mirrors it (``X/Y/Z.py`` -> ``tests/X/Y/test_Z.py``)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "probe", "master", "slave", "app")

# lowest first; a module's layer is the longest prefix that names one
LAYERS = [
    ("common.errors", "common.units"),
    ("common.wire",),
    ("common.science",),
    ("common.proto",),
    ("common.io",),
    ("probe",),
    ("master", "slave"),
    ("app",),
]


def layer_of(module: str) -> int | None:
    if module == "common":  # the package's __init__: a docstring, at the bottom
        return 0
    best, rank = -1, None
    for i, names in enumerate(LAYERS):
        for n in names:
            if (module == n or module.startswith(n + ".")) and len(n) > best:
                best, rank = len(n), i
    return rank


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) for every import in the file, at any depth, resolved to a dotted module."""
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            # ``from common.io import logschema`` imports the submodule common.io.logschema
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names
                    if (ROOT / node.module.replace(".", "/") / f"{a.name}.py").exists()]
    return out


def sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_every_module_has_a_layer():
    missing = [module_name(p) for p in sources() if layer_of(module_name(p)) is None]
    assert not missing, f"modules outside the layer table: {missing}"


@pytest.mark.parametrize("path", sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_upward_import(path):
    me = module_name(path)
    mine = layer_of(me)
    up = [(line, m) for line, m in imports(path)
          if m.split(".")[0] in PACKAGES and (layer_of(m) or 0) > mine]
    assert not up, f"{me} (layer {mine}) imports upwards: {up}"


def test_no_importlib_between_packages():
    """Only the CLI dispatcher loads modules by name, and only its own ``app.commands`` package."""
    bad = []
    for p in sources():
        tree = ast.parse(p.read_text(), str(p))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                    "import_module", "__import__", "find_spec"):
                arg = node.args[0] if node.args else None
                text = ast.unparse(arg) if arg is not None else ""
                if module_name(p) == "app.cli" and text.startswith("f'app.commands."):
                    continue
                if any(pkg in text for pkg in PACKAGES):
                    bad.append(f"{module_name(p)}:{node.lineno}: {ast.unparse(node)}")
    assert not bad, bad


def test_the_table_catches_an_upward_import(tmp_path):
    """The check itself can fail: a science module importing the CLI is reported."""
    assert layer_of("common.science.sim") < layer_of("app.cli")
    assert layer_of("common.io.logschema") > layer_of("common.proto.link") > layer_of("common.science.sim")
    assert layer_of("common.units") == 0 and layer_of("common.errors") == 0 and layer_of("common.unknown") is None


def mirrored_test(path: Path) -> Path:
    """``X/Y/Z.py`` -> ``tests/X/Y/test_Z.py``: where a module's tests live."""
    rel = path.relative_to(ROOT)
    return ROOT / "tests" / rel.parent / f"test_{rel.name}"


def test_every_module_has_its_mirrored_test_module():
    missing = [str(mirrored_test(p).relative_to(ROOT)) for p in sources() if p.name != "__init__.py"
               and not mirrored_test(p).is_file()]
    assert not missing, f"modules without their test module: {missing}"
    assert mirrored_test(ROOT / "probe" / "netem" / "spec.py") == ROOT / "tests/probe/netem/test_spec.py"
