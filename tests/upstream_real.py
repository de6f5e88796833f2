"""Import the REAL upstream ConceptGraphs code (read-only snapshots in ../shared/upstream/) for tests.

Nothing from upstream is copied into the project: `upstream_session(branch)` puts one snapshot
folder on `sys.path`, imports the upstream modules a test needs and undoes all of it afterwards
(the folder leaves `sys.path`, every `conceptgraph` / `conceptgraph.*` module and every stub this
module added leave `sys.modules`, and whatever `conceptgraph` modules were loaded before, such as
the stand-in's, are put back), so the two branches never mix. Our own package is
`conceptgraphs` (plural) and is never purged.

What is done to make upstream importable on this machine (Python 3.11, no GPU), all in test code:

* Third-party modules that are *only imported* by the upstream modules we load (never called on
  the paths the tests exercise) are replaced by stub modules when they are not installed
  (`STUBBED`). Every attribute of a stub is a placeholder class that raises `UpstreamStubCalled`
  when it is instantiated or called, so a test that does reach a stub fails loudly instead of
  passing on fake behaviour. Installed packages are always used as they are.
* Modules upstream really calls on those paths (`REQUIRED`: torch, open3d, numpy, omegaconf)
  are never stubbed: the tests skip (pytest.importorskip) when one is missing.
* The Python 3.11 fix: upstream's `DetectionList` / `MapObjectList` subclass `list` without an
  `__init__`, and `MapObjectList(device=...)` (what ali-dev's `main()` calls) raises
  `TypeError: MapObjectList() takes no keyword arguments` on 3.11. After the import both classes
  are replaced by subclasses with `__init__(self, *args, device="cpu", **kw)`, in
  `conceptgraph.slam.slam_classes` and in every loaded upstream module that imported the names.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import importlib.util
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path

import pytest

# <repo>/../shared/upstream (no absolute path: the snapshots sit beside the checkout)
UPSTREAM_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "upstream"

BRANCHES = {
    # branch: (snapshot folder, commit)
    "ali-dev": ("concept-graphs-ali-dev", "dc00a8a"),
    "main": ("concept-graphs-main", "5c4da70"),
}

# really called by the upstream code the tests run: never stubbed, the tests skip without them
REQUIRED = ("numpy", "torch", "open3d", "omegaconf")

# module -> why a stub is enough (only imported by the modules below, never called by the tests)
STUBBED = {
    "ultralytics": "YOLO / SAM detector (rerun_realtime_mapping imports it at module level)",
    "open_clip": "CLIP model (only when detections are computed)",
    "openai": "LLM client (utils/vlm.py: `from openai import OpenAI`, used as a type annotation)",
    "supervision": "detection annotations (sv.Detections in type annotations of general_utils / vis)",
    "supervision.draw": "as above (utils/vis.py)",
    "supervision.draw.color": "as above (utils/vis.py: Color, ColorPalette)",
    "faiss": "nearest neighbours of compute_overlap_matrix* (not used by merge_obj2_into_obj1)",
    "pandas": "logging_metrics' DataFrame export (a method the tests never call)",
    "kornia": "utils/geometry.py transforms (imported by optional_rerun_wrapper)",
    "kornia.geometry": "as above",
    "kornia.geometry.linalg": "as above",
    "imageio": "dataset loaders (dataset/datasets_common.py)",
    "natsort": "dataset loaders (dataset/datasets_common.py)",
    "gradslam": "main branch dataset loaders (dataset/datasets_common.py)",
    "gradslam.datasets": "as above",
    "gradslam.geometry": "as above",
    "gradslam.geometry.geometryutils": "as above",
    "gradslam.slam": "as above",
    "gradslam.slam.pointfusion": "as above",
    "gradslam.structures": "as above",
    "gradslam.structures.rgbdimages": "as above",
}

# what each branch's tests import (in this order)
MODULES = {
    "ali-dev": ("conceptgraph.slam.slam_classes", "conceptgraph.slam.utils", "conceptgraph.utils.vlm",
                "conceptgraph.utils.general_utils"),
    "main": ("conceptgraph.slam.slam_classes", "conceptgraph.slam.utils"),
}
REALTIME_MODULE = "conceptgraph.slam.rerun_realtime_mapping"


class UpstreamStubCalled(RuntimeError):
    """A stubbed third-party name was really used: the test needs the real package."""


def _placeholder(module: str, name: str) -> type:
    def fail(*_a, **_k):
        raise UpstreamStubCalled(f"{module}.{name} is a test stub (tests/upstream_real.py: {module} is not "
                                 f"installed; {STUBBED.get(module, '')}); this path needs the real package")

    return type(name, (), {"__init__": fail, "__call__": fail, "__module__": module})


class StubModule(types.ModuleType):
    """A module whose every public attribute is a placeholder that raises when used."""

    __path__: list = []          # a package, so `import a.b` finds its (stubbed) submodules

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        value = _placeholder(self.__name__, name)
        setattr(self, name, value)
        return value


def _is_upstream(name: str) -> bool:
    # NOT a prefix test on "conceptgraph": our own package `conceptgraphs` must stay loaded
    return name == "conceptgraph" or name.startswith("conceptgraph.")


def _purge_upstream() -> None:
    for name in [n for n in sys.modules if _is_upstream(n)]:
        del sys.modules[name]


def snapshot_dir(branch: str) -> Path:
    return UPSTREAM_ROOT / BRANCHES[branch][0]


def require_snapshot(branch: str) -> Path:
    folder = snapshot_dir(branch)
    if not (folder / "conceptgraph" / "slam" / "slam_classes.py").is_file():
        pytest.skip(f"upstream ConceptGraphs snapshot not found at {folder} (expected "
                    f"<repo>/../shared/upstream/{BRANCHES[branch][0]}/conceptgraph): the real-upstream "
                    "compatibility tests need it")
    return folder


def require_packages() -> None:
    for name in REQUIRED:
        pytest.importorskip(name, reason=f"real upstream ConceptGraphs needs {name} (it is called, not only "
                                         "imported, so it cannot be stubbed)")


@dataclass
class Upstream:
    """One imported snapshot: its modules and the 3.11-fixed classes."""

    branch: str
    commit: str
    folder: Path
    modules: dict = field(default_factory=dict)
    stubs: list = field(default_factory=list)          # names stubbed for this session
    original_classes: dict = field(default_factory=dict)

    def __getitem__(self, dotted: str):
        """`up["slam.utils"]` -> the module conceptgraph.slam.utils."""
        return self.modules[f"conceptgraph.{dotted}"]

    @property
    def slam_classes(self):
        return self["slam.slam_classes"]

    @property
    def slam_utils(self):
        return self["slam.utils"]

    @property
    def general_utils(self):
        return self["utils.general_utils"]

    @property
    def MapObjectList(self):
        return self.slam_classes.MapObjectList

    @property
    def DetectionList(self):
        return self.slam_classes.DetectionList

    @property
    def MapEdgeMapping(self):
        return self.slam_classes.MapEdgeMapping

    def load(self, dotted: str):
        """Import one more upstream module (e.g. the realtime mapping module) inside the session,
        with the 3.11 fix applied to its imported names."""
        mod = importlib.import_module(dotted)
        self.modules[dotted] = mod
        self._patch_names()
        return mod

    def _patch_names(self) -> None:
        fixed = {orig: getattr(self.slam_classes, name) for name, orig in self.original_classes.items()}
        for name, mod in list(sys.modules.items()):
            if not _is_upstream(name) or mod is None:
                continue
            for attr in ("DetectionList", "MapObjectList"):
                value = mod.__dict__.get(attr)
                if value in fixed:
                    setattr(mod, attr, fixed[value])


def _fix_list_classes(up: Upstream) -> None:
    """The shipped shim's Python 3.11 fix (`conceptgraphs_refobj.upstream.fix_list_classes`):
    DetectionList / MapObjectList replaced by subclasses that accept `device=`."""
    from conceptgraphs_refobj.upstream import fix_list_classes

    sc = up.slam_classes
    before = {name: getattr(sc, name) for name in ("DetectionList", "MapObjectList")}
    up.fixed_names = fix_list_classes()
    for name, orig in before.items():
        up.original_classes[name] = orig
    up._patch_names()


@contextlib.contextmanager
def upstream_session(branch: str, extra_modules: tuple = ()):
    """Import upstream `branch` ("ali-dev" or "main") from its snapshot; undo everything on exit."""
    folder = require_snapshot(branch)
    require_packages()
    # another test's stand-in `conceptgraph` modules (tests/upstream_standin) are put back afterwards
    previous = {n: m for n, m in sys.modules.items() if _is_upstream(n)}
    _purge_upstream()
    added_stubs = []
    for name in STUBBED:
        if name in sys.modules:
            continue
        parent_installed = "." in name and not isinstance(sys.modules.get(name.split(".")[0]), StubModule)
        if parent_installed or importlib.util.find_spec(name) is not None:
            continue        # the real package is installed: use it
        sys.modules[name] = StubModule(name)
        added_stubs.append(name)
    for name in added_stubs:                  # parent.child attributes, as a real import sets them
        if "." in name:
            parent, _, child = name.rpartition(".")
            if isinstance(sys.modules.get(parent), StubModule):
                setattr(sys.modules[parent], child, sys.modules[name])
    sys.path.insert(0, str(folder))
    up = Upstream(branch, BRANCHES[branch][1], folder, stubs=added_stubs)
    import torch

    grad_before = torch.is_grad_enabled()      # upstream's scripts call torch.set_grad_enabled(False) at import
    try:
        # upstream's logging_metrics calls logging.basicConfig(filename='mapping_process.log') at
        # import: import from a scratch folder and drop the handler it adds to the root logger
        import logging
        import shutil
        import tempfile

        root = logging.getLogger()
        handlers_before = list(root.handlers)
        cwd, scratch = os.getcwd(), tempfile.mkdtemp(prefix="upstream_import_")
        os.chdir(scratch)
        try:
            for dotted in MODULES[branch]:
                up.modules[dotted] = importlib.import_module(dotted)
            _fix_list_classes(up)
            for dotted in extra_modules:
                up.load(dotted)
        finally:
            os.chdir(cwd)
            for h in root.handlers[:]:
                if h not in handlers_before:
                    root.removeHandler(h)
                    h.close()
            shutil.rmtree(scratch, ignore_errors=True)
        yield up
    finally:
        torch.set_grad_enabled(grad_before)
        with contextlib.suppress(ValueError):
            sys.path.remove(str(folder))
        _purge_upstream()
        sys.modules.update(previous)
        for name in added_stubs:
            if isinstance(sys.modules.get(name), StubModule):
                del sys.modules[name]
