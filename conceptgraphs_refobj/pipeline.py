"""The embedded realtime-mapping pipeline, in the host's phase order, with the stage in its slot.

    frames (detect, associate, fuse; periodic denoise/filter/merge)
      -> refine      (our stage, only when `cfg.refine` is an enabled stage node)
      -> captions    (consolidate each object's captions)
      -> save        (pcd_<suffix>.pkl.gz and obj_json_<suffix>.json, as upstream names them)

This is what `python -m conceptgraphs.slam.rerun_realtime_mapping` runs when upstream
ConceptGraphs is not installed. Outputs go where upstream puts them:
`<dataset_root>/<scene_id>/exps/<exp_suffix>/`. The saved `cfg` leaves out the `refine`
node (the map-level `refobj` record carries the stage's settings), so a run with
`refine=off` writes byte-identical files to a run that never heard of the stage.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from .errors import ConfigError, InputError

log = logging.getLogger("conceptgraphs_refobj.pipeline")

SYNTHETIC_SCENES = ("room0_like", "room2_like")


@dataclass
class PipelineRun:
    """What one run did, in order: `events` names each phase as it ran."""

    exp_dir: Path
    pcd_path: Path | None = None
    obj_json_path: Path | None = None
    render_path: Path | None = None
    rerun_path: Path | None = None
    report: object | None = None
    library: object | None = None
    summary_refusals: int = 3                  # report.SUMMARY_REFUSALS; set from the stage node
    events: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


def dataset_dir(cfg: DictConfig) -> Path:
    from .config import resolve_path

    return resolve_path(cfg.dataset_root) / str(cfg.scene_id)


def ensure_dataset(cfg: DictConfig) -> Path:
    """The sequence folder; the embedded default scene is rendered once when it is missing."""
    root = dataset_dir(cfg)
    gen = cfg.get("generate_missing", {}) or {}
    synthetic = str(cfg.scene_id) in SYNTHETIC_SCENES and gen.get("enabled", True)
    complete = (root / "traj.txt").exists() or (root / "trajectory.log").exists()
    if complete and not (synthetic and not (root / "refs" / "refs.yaml").exists()):
        return root
    if synthetic and complete and any(root.iterdir()):
        raise InputError(root, "looks like an interrupted render (no refs/refs.yaml): delete the folder "
                               "and run again to render it afresh")
    if synthetic and root.is_dir() and any(root.iterdir()):
        raise InputError(root, f"holds files but no sequence (no traj.txt): the scene '{cfg.scene_id}' is rendered "
                               "only into a missing or empty folder (an interrupted render leaves such a folder: delete "
                               "it; other files: move them away or set dataset_root=)")
    if synthetic:
        from .synth.replica import render_scene

        log.info("%s is missing: rendering the synthetic scene '%s' there (%d frames, scale %s)",
                 root, cfg.scene_id, int(gen.get("frames", 400)), gen.get("scale", 0.5))
        return render_scene(str(cfg.scene_id), root, int(gen.get("frames", 400)), float(gen.get("scale", 0.5)),
                            seed=int(gen.get("seed", 0)), refs=list(gen.get("refs", ["chair", "table", "sofa"])),
                            progress=bool(cfg.get("progress", True)))
    raise InputError(root, "no sequence here (expected traj.txt + results/ in Replica layout, or trajectory.log); "
                           f"set dataset_root= and scene_id=, or scene_id= one of {list(SYNTHETIC_SCENES)} "
                           "to render the embedded scene")


def consolidate_captions(objects: list[dict]) -> None:
    """Upstream asks an LLM; offline we keep each object's most frequent caption."""
    for obj in objects:
        caps = [c for c in obj.get("captions") or [] if isinstance(c, str) and c]
        obj["consolidated_caption"] = Counter(caps).most_common(1)[0][0] if caps else ""


def _saved_cfg(cfg: DictConfig) -> dict:
    plain = OmegaConf.to_container(cfg, resolve=True)
    plain.pop("refine", None)
    return plain


def _refs_dir(node: DictConfig, root: Path) -> Path:
    from .config import resolve_path

    if node.get("refs"):
        return resolve_path(node.refs)
    if (root / "refs" / "refs.yaml").exists():
        return root / "refs"
    raise ConfigError(f"refine.refs is not set and {root / 'refs'} holds no refs.yaml: "
                      "pass refine.refs=/path/to/library")


def run_pipeline(cfg: DictConfig, progress: bool | None = None) -> PipelineRun:
    """Map the sequence, refine (when configured), consolidate captions, save; see the module doc."""
    import open3d as o3d

    from .config import as_flag, stage_node
    from .io.mapfile import MapFile, save_map
    from .io.objjson import write_obj_json
    from .io.replica import load_replica_sequence
    from .mapping.mapper import Mapper, MapperConfig
    from .report import summary_refusals
    from .session import RefineSession
    from .synth.detector import SimulatedDetector

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    progress = bool(cfg.get("progress", True)) if progress is None else progress
    node = stage_node(cfg)                       # fails loudly on `refine` as a plain string
    refusals = summary_refusals(node)            # a bad value stops here, not when the summary prints
    root = ensure_dataset(cfg)
    exp_dir = root / "exps" / str(cfg.exp_suffix)
    run = PipelineRun(exp_dir=exp_dir, summary_refusals=refusals)

    known = set(MapperConfig.__dataclass_fields__)
    extra = OmegaConf.to_container(cfg.mapper, resolve=True) if cfg.get("mapper") is not None else {}
    unknown = set(extra) - known
    if unknown:
        raise ConfigError(f"unknown mapper option(s) {sorted(unknown)}; known: {sorted(known)}")
    mcfg = MapperConfig(**{**extra, "stride": int(cfg.stride), "voxel_size": float(cfg.downsample_voxel_size),
                           "seed": int(cfg.get("seed", 0))})
    seq = load_replica_sequence(root)
    refining = node is not None and as_flag(node, "enabled", True)
    # one text model in memory, not two: the stage's own (refine.embedder.* overrides hold) when
    # it is a sentence model, else the default one for the mapper alone
    shares_model = refining and str(node.embedder.get("_target_", "")).endswith("SentenceEmbedder")
    embedder = None
    if cfg.get("features", "sentence") == "sentence":
        from .config import build_embedder
        from .embed.sentence import SentenceEmbedder

        embedder = build_embedder(node) if shares_model else SentenceEmbedder()
    t0 = time.perf_counter()
    mapper = Mapper(seq, mcfg, segmenter=SimulatedDetector(seq, mcfg), embedder=embedder)
    mapper.run(progress=progress)
    data = mapper.to_map()
    data["cfg"].update(_saved_cfg(cfg))
    run.timings["mapping_s"] = time.perf_counter() - t0
    run.events.append("frames")
    mapfile = MapFile(data, "ali-dev")

    if refining:
        t1 = time.perf_counter()
        session = RefineSession.from_config(node, _refs_dir(node, root), embedder=embedder if shares_model else None)
        before = mapfile
        # the frames just mapped tell which space is empty (adaptive rules)
        mapfile, report = session.refine_map(mapfile, views=session.views(seq),
                                             map_voxel=float(cfg.downsample_voxel_size))
        run.report, run.library = report, session.library
        run.timings["refine_s"] = time.perf_counter() - t1
        run.events.append("refine")
        _visualise(node, before, mapfile, report, exp_dir, run)

    consolidate_captions(mapfile.objects)
    run.events.append("captions")

    if cfg.get("save_pcd", True):
        run.pcd_path = save_map(mapfile, exp_dir / f"pcd_{cfg.exp_suffix}.pkl.gz")
    if cfg.get("save_json", True):
        run.obj_json_path = write_obj_json(exp_dir / f"obj_json_{cfg.exp_suffix}.json", mapfile.objects,
                                           mapfile.data.get("refobj"))
    run.events.append("save")
    return run


def _visualise(node: DictConfig, before, after, report, exp_dir: Path, run: PipelineRun) -> None:
    from .io.mapfile import placed_labels

    rec = after.data.get("refobj", {})
    if node.get("render_png", False):
        from .viz import render_before_after

        run.render_path = render_before_after(before.objects, after.objects, placed_labels(rec, output=False),
                                              exp_dir / "refine_before_after.png",
                                              after_refined=placed_labels(rec, output=True))
    rr_cfg = node.get("rerun", {}) or {}
    if rr_cfg.get("enabled", False):
        from .viz_rerun import log_refinement

        save = rr_cfg.get("save") or str(exp_dir / "refine.rrd")
        run.rerun_path = log_refinement(before.objects, after.objects, report, save=save,
                                        spawn=bool(rr_cfg.get("spawn", False)))


def _print_run(run: PipelineRun) -> None:
    if run.report is not None:
        from .report import print_summary

        print_summary(run.report, run.library, refusals=run.summary_refusals)
    for label, path in (("map", run.pcd_path), ("scene graph", run.obj_json_path),
                        ("render", run.render_path), ("rerun recording", run.rerun_path)):
        if path is not None:
            print(f"wrote {label}: {path}")
    times = ", ".join(f"{k.removesuffix('_s')} {v:.1f} s" for k, v in run.timings.items())
    print(f"phases: {' -> '.join(run.events)} ({times})")


def _embedded(cfg: DictConfig) -> None:
    import sys

    from .errors import RefobjError

    try:
        _print_run(run_pipeline(cfg))
    except RefobjError as exc:
        print(f"rerun_realtime_mapping: error: {exc}", file=sys.stderr)
        sys.exit(2)


def embedded_main() -> None:
    """The Hydra app behind `python -m conceptgraphs.slam.rerun_realtime_mapping` without upstream."""
    import hydra

    from .hydra_cli import run_app

    run_app("rerun_realtime_mapping", hydra.main(version_base=None, config_path="pkg://conceptgraphs_refobj.conf",
                                                 config_name="embedded_mapping")(_embedded), "embedded_mapping")
