"""`python -m conceptgraphs_refobj.experiment [-m] scene=... stride=... method=...`: one cell of the grid.

Each job runs five cached stages; a stage reruns only when its inputs or settings change:

    scene    <work>/scenes/<scene>-seed<s>-f<frames>-x<scale>/    (synthetic scenes: rendered once)
    map      <work>/maps/<scene>_s<stride>_<key>.pkl.gz            (the embedded mapper)
    refine   <work>/refined/<scene>_s<stride>_<method>_<key>.pkl.gz (+ .json: the stage's record)
    metrics  <work>/metrics/<refined name>_v<eval voxel>_<key>.json
    checks   <work>/checks/<refined name>_<key>.json    (every placement against the scene's truth)

Keys are hashes of everything the stage depends on (the upstream stage's key and this
stage's resolved settings), so two methods with the same settings share outputs and a
changed setting never reads a stale file. Every write is atomic, so parallel jobs (joblib,
SLURM) can share one work_dir. The job's result, one row of Table 2, goes to
`<work>/results/<scene>__s<stride>__<method>.json`; `conceptgraphs_refobj.aggregate` turns them
into the paper's tables and figures.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sys
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from .errors import ConfigError, InputError, RefobjError

log = logging.getLogger("conceptgraphs_refobj.experiment")

SYNTHETIC = ("room0_like", "room2_like")
# settings that change how fast or how loudly a stage runs, not what it computes
NOT_PART_OF_KEY = ("progress", "workers", "cache_dir", "render_png", "rerun")


def digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"\0")
    return h.hexdigest()[:12]


def _write_json(path: Path, data: dict) -> None:
    from .io.atomic import atomic_write

    with atomic_write(path, "w") as fh:
        json.dump(data, fh, indent=2, default=float)


def scene_dir(cfg: DictConfig, work: Path) -> tuple[Path, str]:
    """The scene folder and its key; synthetic scenes are rendered into the cache once."""
    from .config import resolve_path

    name = str(cfg.scene)
    if name not in SYNTHETIC:
        path = resolve_path(name)
        if not (path / "traj.txt").exists():
            raise InputError(path, f"not a Replica-layout scene (no traj.txt), and not one of {list(SYNTHETIC)}")
        return path, digest("scene", str(path), _folder_digest(path))
    from .synth.scene import SCENE_VERSION

    key = f"{name}-v{SCENE_VERSION}-seed{int(cfg.seed)}-f{int(cfg.frames)}-x{float(cfg.scale):g}"
    out = work / "scenes" / key
    if (out / "traj.txt").exists() and (out / "refs" / "refs.yaml").exists():
        return out, key
    from .synth.replica import render_scene

    log.info("rendering %s into %s", key, out)
    render_scene(name, out, int(cfg.frames), float(cfg.scale), seed=int(cfg.seed), progress=bool(cfg.progress))
    return out, key


def map_stage(cfg: DictConfig, work: Path, scene: Path, scene_key: str) -> tuple[Path, str, dict]:
    from .map import build_map

    mapper = OmegaConf.to_container(cfg.mapper, resolve=True) if cfg.get("mapper") is not None else {}
    settings = {"stride": int(cfg.stride), "voxel_size": float(cfg.voxel_size), "seed": int(cfg.seed), **mapper}
    key = digest("map", scene_key, settings)
    out = work / "maps" / f"{Path(str(cfg.scene)).name}_s{int(cfg.stride)}_{key}.pkl.gz"
    meta = out.parent / (out.name[:-len(".pkl.gz")] + ".json")
    if out.exists() and meta.exists():
        return out, key, json.loads(meta.read_text())
    data = build_map(scene, out, progress=bool(cfg.progress), **{k: v for k, v in settings.items()})
    info = {"mapping_s": data["cfg"]["mapping_time_s"], "objects": len(data["objects"]), "settings": settings}
    _write_json(meta, info)
    return out, key, info


def refine_stage(cfg: DictConfig, work: Path, map_path: Path, map_key: str, refs: Path,
                 scene: Path | None = None) -> tuple[Path, str, dict]:
    """`scene`: the rendered sequence; its frames give the free-space check (adaptive rules)."""
    from .config import as_flag
    from .io.mapfile import load_map, save_map
    from .session import RefineSession

    node = cfg.refine
    if not as_flag(node, "enabled", True):
        return map_path, map_key, {"placed": 0, "attempts": 0, "refine_s": 0.0, "pairs": 0}
    settings = {k: v for k, v in OmegaConf.to_container(node, resolve=True).items() if k not in NOT_PART_OF_KEY}
    settings["refs"] = str(refs)
    settings["views"] = None if scene is None else str(scene)
    key = digest("refine", map_key, settings, _library_digest(refs))
    out = work / "refined" / f"{map_path.name[:-len('.pkl.gz')]}_{cfg.method_name}_{key}.pkl.gz"
    meta = out.parent / (out.name[:-len(".pkl.gz")] + ".json")
    if out.exists() and meta.exists():
        return out, key, json.loads(meta.read_text())
    mapfile = load_map(map_path)
    session = RefineSession.from_config(node, refs)
    t0 = time.perf_counter()
    refined, report = session.refine_map(mapfile, views=session.views(scene))
    info = {"refine_s": time.perf_counter() - t0, "placed": len(report.placements), "attempts": report.n_attempts,
            "pairs": len(report.decisions), "rule": report.rule,
            "placements": [{k: p[k] for k in ("object_index", "ref_id", "fitness", "registrar", "voxel_size")}
                           for p in report.refobj_record()["placements"]]}
    save_map(refined, out)
    _write_json(meta, info)
    return out, key, info


def _wrong_placements(pred: Path, map_path: Path, refs: Path, gt: Path) -> list[str]:
    """Every placement checked against the scene's true poses (refs/truth.yaml); the wrong ones."""
    import yaml

    from .eval.placements import check, object_instances
    from .io.mapfile import load_map
    from .io.references import load_library

    truth_path = refs / "truth.yaml"
    if not truth_path.exists():
        return []
    truth = (yaml.safe_load(truth_path.read_text()) or {}).get("placements", [])
    points = {r.id: r.points for r in load_library(refs, seed=0)}
    rows = check(load_map(pred).data.get("refobj", {}), truth, points, object_instances(map_path, gt))
    out = []
    for r in rows:
        if r["wrong"]:
            err = "" if r["rot_deg"] is None else f": {r['rot_deg']:.1f} deg, {r['trans_m'] * 100:.1f} cm"
            out.append(f"{r['reference']} on object {r['object']}{err} {r.get('note', '')}".strip())
    return out


def _folder_digest(path: Path) -> str:
    """Cheap fingerprint of a sequence or GT folder: every file's name, size and mtime (not the
    pipeline outputs under `exps/`, nor the reference library under `refs/`, which has its own
    content digest and does not change the map)."""
    if path.is_file():
        st = path.stat()
        return digest(path.name, st.st_size, st.st_mtime_ns)
    rows = [(str(p.relative_to(path)), p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(path.rglob("*")) if p.is_file() and not {"exps", "refs"} & set(p.relative_to(path).parts)]
    return digest(rows)


def _library_digest(refs: Path) -> str:
    """Content hash of refs.yaml and every file beside it: an edited model is a new library."""
    h = hashlib.sha256()
    for p in sorted(refs.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(refs)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:12]


def _stem(pred: Path) -> str:
    return pred.name[:-len(".pkl.gz")] if pred.name.endswith(".pkl.gz") else pred.stem


def metrics_stage(cfg: DictConfig, work: Path, pred: Path, gt: Path) -> dict:
    from .eval.maps import evaluate_map

    key = digest("metrics", str(pred), str(gt), _folder_digest(gt), float(cfg.eval_voxel))
    out = work / "metrics" / f"{_stem(pred)}_v{float(cfg.eval_voxel):g}_{key}.json"
    if out.exists():
        return json.loads(out.read_text())
    m = evaluate_map(pred, gt, voxel_size=float(cfg.eval_voxel))
    _write_json(out, m)
    return m


def checks_stage(work: Path, pred: Path, pred_key: str, map_path: Path, refs: Path, gt: Path) -> list[str]:
    """`_wrong_placements`, cached like the metrics: keyed by the refine stage's key (which holds
    the map's, the settings and the library's content, truth.yaml included) and the GT folder."""
    key = digest("checks", pred_key, _folder_digest(gt))
    out = work / "checks" / f"{_stem(pred)}_{key}.json"
    if out.exists():
        return json.loads(out.read_text())["wrong"]
    wrong = _wrong_placements(pred, map_path, refs, gt)
    _write_json(out, {"wrong": wrong})
    return wrong


def _check_job(cfg: DictConfig) -> None:
    """What the experiment reads from the command line, checked before any work: the method,
    the numbers, and the stage's own paths (the experiment sets them itself)."""
    from .config import number

    if not cfg.get("method_name"):
        raise ConfigError("method_name is not set: choose a method (method=baseline|fpfh_0.02|fpfh_0.10|ours|...)")
    number(cfg, "stride", 4, integer=True, minimum=1)
    number(cfg, "frames", 400, integer=True, minimum=1)
    for key in ("scale", "voxel_size", "eval_voxel"):
        number(cfg, key, None, positive=True)
    node = cfg.get("refine")
    if node is not None and node.get("dataset"):
        raise ConfigError("refine.dataset is not read by the experiment: the scene's own frames are the "
                          "stage's views (choose the scene with scene=)")
    if node is not None and node.get("refs") and cfg.get("refs") and str(node.refs) != str(cfg.refs):
        raise ConfigError(f"refs={cfg.refs} and refine.refs={node.refs} disagree: give the library once, as refs=")


def run_job(cfg: DictConfig) -> dict:
    from .config import resolve_path

    _check_job(cfg)
    work = resolve_path(cfg.work_dir)
    t0 = time.perf_counter()
    scene, scene_key = scene_dir(cfg, work)
    given = cfg.get("refs") or cfg.refine.get("refs")           # refs= (or the stage's own refine.refs=)
    refs = resolve_path(given) if given else scene / "refs"
    gt = resolve_path(cfg.gt) if cfg.get("gt") else scene
    map_path, map_key, map_info = map_stage(cfg, work, scene, scene_key)
    pred, pred_key, ref_info = refine_stage(cfg, work, map_path, map_key, refs, scene)
    m = metrics_stage(cfg, work, pred, gt)
    wrong = checks_stage(work, pred, pred_key, map_path, refs, gt) if ref_info.get("placed") else []
    row = {"scene": Path(str(cfg.scene)).name, "stride": int(cfg.stride), "method": str(cfg.method_name),
           "miou": m["miou"], "giou": m["giou"], "unmatched": m["unmatched"], "orphans": m["orphans"],
           "n_gt": m.get("n_gt"), "n_pred": m.get("n_pred"), "placed": ref_info.get("placed", 0),
           "wrong": len(wrong), "wrong_placements": wrong,
           "attempts": ref_info.get("attempts", 0), "refine_s": ref_info.get("refine_s", 0.0),
           "mapping_s": map_info.get("mapping_s"), "map": str(map_path), "pred": str(pred), "gt": str(gt),
           "job_s": time.perf_counter() - t0,
           "key": digest("result", pred_key, str(gt), float(cfg.eval_voxel))}
    # one file per distinct configuration: a sweep over seeds or refine settings never overwrites
    _write_json(work / "results" / f"{row['scene']}__s{row['stride']}__{row['method']}__{row['key']}.json", row)
    return row


@hydra.main(version_base=None, config_path="pkg://conceptgraphs_refobj.conf", config_name="experiment")
def main(cfg: DictConfig) -> None:
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        row = run_job(cfg)
    except RefobjError as exc:
        print(f"experiment: error: {exc}", file=sys.stderr)
        sys.exit(2)
    print(f"{row['scene']} stride {row['stride']} {row['method']}: mIoU {row['miou']:.3f} gIoU {row['giou']:.3f} "
          f"unmatched {row['unmatched']} orphans {row['orphans']} placed {row['placed']} wrong {row['wrong']} "
          f"({row['job_s']:.1f} s)")
    for w in row["wrong_placements"]:
        print(f"  WRONG placement: {w}")


if __name__ == "__main__":
    from .hydra_cli import run_app

    run_app("experiment", main, "experiment")
