"""Running upstream ConceptGraphs' realtime pipeline with the stage in it, without editing upstream.

`install_hooks(module)` wraps three functions *in the namespace of*
`conceptgraph.slam.rerun_realtime_mapping` (the names its `main()` looks up at call time):

* `consolidate_captions` (where the version has it): the first call happens right after the
  frame loop; before passing it on, the hook runs the stage once on `main()`'s local
  `objects` (and hands over its `clip_model` / `clip_tokenizer` when present).
* `save_pointcloud(..., cfg=..., objects=..., exp_out_path=..., exp_suffix=...)`: runs the stage
  (if captions did not already) before saving; after upstream wrote
  `pcd_<suffix>.pkl.gz`, the map-level `refobj` record is added to that file (atomically).
* `save_obj_json`: after upstream wrote `obj_json_<suffix>.json`, each refined
  `object_N` entry gains `reference` (id, label, description, affordances, pose, fitness).

The stage runs at most once per `main()` call. Objects are refined in place (same dicts,
same order, no new key), so upstream's `MapEdgeMapping` indices stay valid and later merges
still work. What this relies on in upstream is listed in `third_party/README.md`.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("conceptgraphs_refobj.upstream")

UPSTREAM_MODULE = "conceptgraph.slam.rerun_realtime_mapping"


class StageHook:
    """Per-job state: a Hydra multirun calls upstream's task function once per job in one
    process, so the state resets whenever a new job's `cfg` object shows up."""

    def __init__(self):
        self._job_cfg = None
        self.jobs = 0
        self._reset()

    def _reset(self) -> None:
        self.ran = False
        self.report = None
        self.calls = 0          # how many times the stage ran in this job (0 or 1)
        self.trigger = None     # the upstream function whose first call ran it

    def begin(self, cfg) -> None:
        if cfg is not None and cfg is not self._job_cfg:
            self._job_cfg = cfg  # a strong reference: no other job's cfg can reuse its id
            self.jobs += 1
            self._reset()

    def run_once(self, objects, cfg, clip_model=None, clip_tokenizer=None, trigger: str = "") -> None:
        from .config import as_flag, stage_node
        from .host import refine_objects

        self.begin(cfg)
        if self.ran or objects is None or cfg is None:
            return
        self.ran = True
        node = stage_node(cfg)
        if node is None or not as_flag(node, "enabled", True):
            return
        self.calls += 1
        self.trigger = trigger
        voxel = cfg.get("downsample_voxel_size") if hasattr(cfg, "get") else None
        self.report = refine_objects(objects, node, clip_model=clip_model, clip_tokenizer=clip_tokenizer,
                                     map_voxel=voxel)
        log.info("refine: %d reference(s) placed", len(self.report.placements))

    def record_into_saved_map(self, path: Path) -> None:
        from .io.mapfile import load_map, save_map

        if self.report is None or not path.exists():
            return
        mapfile = load_map(path)
        mapfile.data["refobj"] = self.report.refobj_record()
        save_map(mapfile, path)

    def record_into_obj_json(self, path: Path) -> None:
        from .io.atomic import atomic_write
        from .io.objjson import reference_entry

        if self.report is None or not path.exists():
            return
        entries = json.loads(path.read_text())
        for d in self.report.placements:
            index = _live_index(d, self.report.placements)
            key = f"object_{index + 1}" if index is not None else None
            if key not in entries:
                log.warning("%s has no entry %s for refined object %s", path, key, index)
                continue
            entries[key]["reference"] = reference_entry(d.record())
        with atomic_write(path, "w") as fh:
            json.dump(entries, fh, indent=2)


def _live_index(d, placements) -> int | None:
    """Where a placement is in the host's live list after `io.live.apply_in_place`: its object,
    or for a placement on a split rest (`rest_of`) the rest appended at the end."""
    if d.rest_of is None:
        return d.object_index
    source = next((p for p in placements if p.rest_of is None and p.object_index == d.rest_of), None)
    return None if source is None or source.split is None else source.split.get("new_index")


def refine_off(cfg) -> bool:
    """The host config has a `refine` node that disables the stage (`+refine=off`)."""
    from .config import as_flag, stage_node

    if cfg is None or not hasattr(cfg, "get") or cfg.get("refine") is None:
        return False
    node = stage_node(cfg)
    return node is None or not as_flag(node, "enabled", True)


def without_refine(cfg):
    """A copy of the host's cfg without our `refine` node (the original is not changed)."""
    import copy

    from omegaconf import DictConfig, open_dict

    out = copy.deepcopy(cfg)
    if isinstance(out, DictConfig):
        with open_dict(out):
            out.pop("refine", None)
    elif isinstance(out, dict):
        out.pop("refine", None)
    return out


def in_frame_loop(caller: dict) -> bool:
    """Whether upstream's `main()` calls from inside its frame loop (`for frame_idx in
    trange(len(dataset))`): a periodic save before the last frame."""
    frame, dataset = caller.get("frame_idx"), caller.get("dataset")
    if not isinstance(frame, int) or dataset is None:
        return False
    try:
        return frame < len(dataset) - 1
    except TypeError:
        return False


def install_hooks(module) -> StageHook:
    """Wrap the module's captioning and saving functions; returns the hook (for its report)."""
    hook = StageHook()
    ns = module.__dict__

    if callable(ns.get("consolidate_captions")):
        original_captions = ns["consolidate_captions"]

        @functools.wraps(original_captions)
        def consolidate_captions(*args, **kwargs):
            caller = sys._getframe(1).f_locals
            hook.begin(caller.get("cfg"))          # a new multirun job resets the state first
            if not hook.ran:
                hook.run_once(caller.get("objects"), caller.get("cfg"), caller.get("clip_model"),
                              caller.get("clip_tokenizer"), trigger="consolidate_captions")
            return original_captions(*args, **kwargs)

        ns["consolidate_captions"] = consolidate_captions

    if callable(ns.get("save_pointcloud")):
        original_save = ns["save_pointcloud"]

        @functools.wraps(original_save)
        def save_pointcloud(*args, **kwargs):
            caller = sys._getframe(1).f_locals
            given = dict(zip(("exp_suffix", "exp_out_path", "cfg", "objects"), args)) | kwargs
            cfg_now = given.get("cfg", caller.get("cfg"))
            if refine_off(cfg_now) and "refine" in cfg_now:
                # upstream saves the whole cfg: without the stage it must not carry our node, so
                # that `+refine=off` writes what a run without this package writes
                off = without_refine(cfg_now)
                if "cfg" in kwargs:
                    kwargs["cfg"] = off
                else:
                    args = tuple(off if i == 2 else a for i, a in enumerate(args))
            if in_frame_loop(caller):
                # `periodically_save_pcd`: a snapshot of the map being built; the stage runs on
                # the finished map only (later merges would invalidate a record written now)
                hook.begin(given.get("cfg", caller.get("cfg")))
                return original_save(*args, **kwargs)
            hook.run_once(given.get("objects", caller.get("objects")), given.get("cfg", caller.get("cfg")),
                          caller.get("clip_model"), caller.get("clip_tokenizer"), trigger="save_pointcloud")
            out = original_save(*args, **kwargs)
            exp_out, suffix = given.get("exp_out_path"), given.get("exp_suffix")
            if exp_out is not None and suffix is not None:
                hook.record_into_saved_map(Path(exp_out) / f"pcd_{suffix}.pkl.gz")
            return out

        ns["save_pointcloud"] = save_pointcloud

    if callable(ns.get("save_obj_json")):
        original_json = ns["save_obj_json"]

        @functools.wraps(original_json)
        def save_obj_json(*args, **kwargs):
            hook.begin(sys._getframe(1).f_locals.get("cfg"))
            out = original_json(*args, **kwargs)
            names = ("exp_suffix", "exp_out_path")
            given = dict(zip(names, args)) | {k: v for k, v in kwargs.items() if k in names}
            if "exp_out_path" in given and "exp_suffix" in given:
                hook.record_into_obj_json(Path(given["exp_out_path"]) / f"obj_json_{given['exp_suffix']}.json")
            return out

        ns["save_obj_json"] = save_obj_json

    if not any(callable(ns.get(n)) for n in ("consolidate_captions", "save_pointcloud")):
        log.warning("%s has neither consolidate_captions nor save_pointcloud: the stage cannot hook in; "
                    "call conceptgraphs_refobj.host.refine_objects explicitly", module.__name__)
    return hook


SLAM_CLASSES = "conceptgraph.slam.slam_classes"


def fix_list_classes() -> list[str]:
    """Python 3.11: upstream's `MapObjectList` and `DetectionList` subclass `list` without an
    `__init__` and are built with `device=...`, which `list()` no longer accepts. Replace them,
    in `conceptgraph.slam.slam_classes` and in every upstream module that already imported
    them, by subclasses whose `__init__` takes `device=` (no upstream file is edited). Import
    this before upstream's other modules so their `from ... import MapObjectList` gets the
    fixed class. Returns the names replaced (none where upstream works as it is)."""
    import importlib

    try:
        sc = importlib.import_module(SLAM_CLASSES)
    except ImportError:
        log.debug("%s is not importable: no list classes to fix", SLAM_CLASSES)
        return []
    fixed = []
    for name in ("DetectionList", "MapObjectList"):
        cls = getattr(sc, name, None)
        if cls is None or getattr(cls, "_refobj_py311_fix", False):
            continue
        try:
            cls(device="cpu")
            continue                              # works as it is (Python 3.10)
        except TypeError:
            pass

        def __init__(self, *args, device=None, **kwargs):
            list.__init__(self, *args, **kwargs)
            self.device = device

        new = type(name, (cls,), {"__init__": __init__, "__module__": sc.__name__, "__qualname__": cls.__qualname__,
                                  "_refobj_py311_fix": True,
                                  "__doc__": f"{cls.__doc__ or name} (with an __init__ taking device=: Python 3.11)"})
        setattr(sc, name, new)
        for mod in list(sys.modules.values()):
            if getattr(mod, "__name__", "").startswith("conceptgraph.") and getattr(mod, name, None) is cls:
                setattr(mod, name, new)
        fixed.append(name)
    if fixed:
        log.info("upstream on Python %d.%d: %s given an __init__ that accepts device= (list() takes no "
                 "keywords since 3.11); no upstream file is changed", sys.version_info[0], sys.version_info[1],
                 " and ".join(fixed))
    return fixed


def run_upstream() -> StageHook:
    """Import upstream's realtime mapping module, hook the stage in, run its Hydra `main()`."""
    import importlib

    fix_list_classes()
    module = importlib.import_module(UPSTREAM_MODULE)
    hook = install_hooks(module)
    # Hydra resolves `config_path="../hydra_configs/"` relative to the *file* when the task
    # function's module is "__main__" (how `python -m conceptgraph.slam...` runs it) and as a
    # Python package otherwise, which upstream's hydra_configs (no __init__.py) is not. Run it
    # as upstream's own command would.
    task = getattr(module.main, "__wrapped__", None)
    if task is not None:
        task.__module__ = "__main__"
    # upstream's main() is `@hydra.main(config_path="../hydra_configs", config_name=
    # "rerun_realtime_mapping")`: its command line is checked against that config first, so a
    # mistyped override exits 2 with one line, as in our own apps
    from pathlib import Path

    from .hydra_cli import run_app

    configs = (Path(module.__file__).resolve().parent / ".." / "hydra_configs").resolve()
    if (configs / "rerun_realtime_mapping.yaml").is_file():
        run_app("rerun_realtime_mapping", module.main, "rerun_realtime_mapping", config_dir=str(configs))
    else:
        module.main()
    return hook
