"""The package's layers (docs/ARCHITECTURE.md, "Layers"): every import inside
`conceptgraphs_refobj`, module level or inside a function, points down. A new import that
points up fails here, naming the file, the line and the rule."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

pytestmark = pytest.mark.quick

PKG = Path(__file__).resolve().parents[1] / "conceptgraphs_refobj"

FOUNDATION = {"errors", "vocab", "geometry", "domain", "cli", "edits"}
IO = {"io"}
CORE = {"embed", "registration", "match", "context", "verify", "strategy", "stage"}
# what each group may import (module names relative to the package; a group is a top-level
# module or subpackage)
ALLOWED = {
    **{m: FOUNDATION for m in FOUNDATION},
    "io": FOUNDATION | IO,
    "embed": FOUNDATION | {"embed"},
    "registration": FOUNDATION | IO | {"registration"},
    "match": FOUNDATION | {"embed"},
    "context": FOUNDATION,
    "verify": FOUNDATION | {"registration", "context"},
    "strategy": FOUNDATION | {"registration", "verify"},
    "stage": FOUNDATION | IO | CORE,
    "config": FOUNDATION | IO | CORE,
    "report": FOUNDATION | CORE,
    "mapping": FOUNDATION | IO,                      # its segmenter is injected (synth.detector)
    "synth": FOUNDATION | IO | {"synth"},
    "eval": FOUNDATION | IO | {"eval"},
    "training": FOUNDATION | IO | CORE | {"synth", "training"},
}
# the drivers and commands sit on top and may import anything
TOP = {"session", "refine", "pipeline", "host", "upstream", "experiment", "aggregate", "evaluate", "map",
       "viz", "viz_rerun", "hydra_cli", "__init__"}


def _group(module: str) -> str:
    return module.split(".", 1)[0]


def _imports(path: Path, pkg: Path):
    """(line, imported module relative to the package) for every intra-package import."""
    rel = path.relative_to(pkg).with_suffix("")
    parts = list(rel.parts)
    package = parts[:-1] if parts[-1] != "__init__" else parts[:-1]
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
                if node.level - 1 > len(package):
                    continue
                target = base + (node.module.split(".") if node.module else [])
                names = [a.name for a in node.names] if not node.module else []
                if names:
                    for n in names:
                        yield node.lineno, ".".join(target + [n])
                else:
                    yield node.lineno, ".".join(target)
            elif node.module and node.module.startswith("conceptgraphs_refobj."):
                yield node.lineno, node.module.split(".", 1)[1]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("conceptgraphs_refobj."):
                    yield node.lineno, a.name.split(".", 1)[1]


def _violations(pkg: Path = PKG):
    out = []
    for path in sorted(pkg.rglob("*.py")):
        rel = path.relative_to(pkg)
        if rel.parts[0] == "conf":
            continue
        group = _group(".".join(rel.with_suffix("").parts))
        if group in TOP:
            continue
        assert group in ALLOWED, f"{rel}: module group '{group}' has no layer (add it to tests/test_layers.py)"
        for line, target in _imports(path, pkg):
            tgroup = _group(target)
            if tgroup == group or not target:
                continue
            if tgroup not in ALLOWED[group]:
                out.append(f"{rel}:{line} imports {target} ({group} may import {sorted(ALLOWED[group])})")
    return out


def test_every_import_points_down_the_layers():
    bad = _violations()
    assert not bad, "\n".join(bad)


def test_the_rule_catches_an_upward_import(tmp_path):
    """The checker itself: upward imports, at module level or inside a function, are reported."""
    fake = tmp_path / "conceptgraphs_refobj"
    (fake / "io").mkdir(parents=True)
    (fake / "io" / "bad.py").write_text("from ..synth.render import Renderer\n")
    (fake / "stage.py").write_text("def f():\n    from .mapping.mapper import Mapper\n")
    bad = _violations(fake)
    assert any("io/bad.py:1 imports synth.render" in b for b in bad), bad
    assert any("stage.py:2 imports mapping.mapper" in b for b in bad), bad


@pytest.mark.parametrize("core", ["io", "registration", "match", "strategy", "stage"])
def test_core_never_sees_synthetic_data_mapping_or_evaluation(core):
    assert not {"synth", "mapping", "eval", "training"} & ALLOWED[core]


# -- the tests' own layering: shared helpers live in tests/support.py ------------------------------
TESTS = Path(__file__).resolve().parent


def _test_file_imports(tests: Path = TESTS):
    """'file:line imports module' for every import, module level or inside a function, of a test
    module (`test_*`, also as `tests.test_*`) or of conftest (pytest's, not a helper module) by a
    Python file directly in `tests`."""
    out = []
    for path in sorted(tests.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
                if node.module in (None, "tests"):                   # from tests import test_x
                    names += [a.name for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for name in names:
                last = name.removeprefix("tests.").split(".")[0]
                if last.startswith("test_") or last == "conftest":
                    out.append(f"{path.name}:{node.lineno} imports {name}")
    return out


def test_no_test_file_imports_another_test_file():
    bad = _test_file_imports()
    assert not bad, "move the shared helper into tests/support.py: " + "; ".join(bad)


def test_the_test_import_rule_catches_a_test_module_import(tmp_path):
    (tmp_path / "test_a.py").write_text("from test_b import helper\n")
    (tmp_path / "test_c.py").write_text("def f():\n    import tests.test_b\n    from conftest import x\n")
    (tmp_path / "test_d.py").write_text("from support import helper\nimport testing_tools\n")
    (tmp_path / "test_e.py").write_text("from tests import test_b\n")
    assert _test_file_imports(tmp_path) == ["test_a.py:1 imports test_b", "test_c.py:2 imports tests.test_b",
                                            "test_c.py:3 imports conftest", "test_e.py:1 imports test_b"]
