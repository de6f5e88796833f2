"""`python -m conceptgraphs_refobj.refine map=IN.pkl.gz refs=REFS_DIR out=OUT.pkl.gz [overrides]`

Reads a saved ConceptGraphs map and a reference library, runs the RefineStage,
writes the refined map (same layout) atomically and prints a summary table.
Exit status: 0 on success (also when nothing could be placed), 2 on bad input
or configuration, with a message naming the file and the problem.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from .errors import InputError, RefobjError

log = logging.getLogger("conceptgraphs_refobj.refine")


USAGE = "python -m conceptgraphs_refobj.refine map=IN.pkl.gz refs=DIR out=OUT.pkl.gz"


def _path(cfg: DictConfig, key: str) -> Path:
    from .config import cli_path

    return cli_path(cfg, key, USAGE)


def _one_file_per_run(cfg: DictConfig, outputs: dict) -> None:
    """In a sweep (`-m`), every run writing one fixed file would leave only the last run's: an
    output must name a file of its own per run, through an interpolation (`${hydra:job.num}`,
    `${registrar.voxel_size}`) or in the run's folder (`${hydra:runtime.output_dir}`)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from omegaconf import OmegaConf

    from .errors import ConfigError

    if not HydraConfig.initialized() or HydraConfig.get().mode != RunMode.MULTIRUN:
        return
    run_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    raw = OmegaConf.to_container(cfg, resolve=False)
    for key, path in outputs.items():
        if "${" not in str(raw.get(key, "")) and run_dir not in path.resolve().parents:
            raise ConfigError(f"{key}={path}: in a sweep every run would write this one file; put it in each run's "
                              f"folder: '{key}=${{hydra:runtime.output_dir}}/{path.name}'")


def _check_writable(path: Path, key: str) -> None:
    """The output can be written (`io.atomic.check_writable`); a directory gets a hint."""
    from .io.atomic import check_writable

    if path.is_dir():
        raise InputError(path, f"{key} is a directory; give a file name such as refined.pkl.gz")
    check_writable(path, key)


def _write(path: Path, key: str, write):
    """`write()`, with a failure of the file system (full, gone read-only) as one line naming the file."""
    try:
        return write()
    except OSError as exc:
        raise InputError(path, f"{key}: cannot write ({exc.strerror or exc})") from None


def max_map_bytes(cfg: DictConfig) -> int:
    """`max_map_bytes` (null: the default) as a positive integer, or a ConfigError."""
    from .errors import ConfigError
    from .io.mapfile import DEFAULT_MAX_MAP_BYTES

    value = cfg.get("max_map_bytes")
    if value is None:
        return DEFAULT_MAX_MAP_BYTES
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ConfigError(f"max_map_bytes must be a positive number of bytes, got {value!r}")
    return value


def run(cfg: DictConfig) -> dict:
    """The whole job; returns the `refobj` record written into the output map."""
    import open3d as o3d

    from .config import as_flag, load_stage_library
    from .io.mapfile import load_map, save_map
    from .report import print_summary, summary_refusals
    from .session import RefineSession

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    map_path, refs_path, out_path = _path(cfg, "map"), _path(cfg, "refs"), _path(cfg, "out")
    if out_path.resolve() == map_path.resolve() and not as_flag(cfg, "overwrite", False):
        raise InputError(out_path, "out is the input map; refusing to replace it (pass overwrite=true)")
    outputs = {"out": out_path, **{key: _path(cfg, key) for key in ("obj_json", "render") if cfg.get(key)}}
    seen: dict[Path, str] = {}
    for key, path in outputs.items():
        if key != "out" and path.resolve() == map_path.resolve():
            raise InputError(path, f"{key} is the input map; refusing to replace it")
        if path.resolve() in seen:
            raise InputError(path, f"{seen[path.resolve()]} and {key} name the same file; give each its own")
        seen[path.resolve()] = key
    _one_file_per_run(cfg, outputs)
    for key, path in outputs.items():
        _check_writable(path, key)                     # before the stage runs, not after
    refusals = summary_refusals(cfg)
    mapfile = load_map(map_path, max_bytes=max_map_bytes(cfg))
    library = load_stage_library(cfg, refs_path)
    log.info("map %s: %d objects (%s layout); %d references", map_path, len(mapfile.objects),
             mapfile.layout, len(library))
    if not as_flag(cfg, "enabled", True):
        log.info("refine.enabled=false: writing the map unchanged")
        _write(out_path, "out", lambda: save_map(mapfile, out_path))
        return {}
    session = RefineSession.from_config(cfg, library=library)
    dataset = _path(cfg, "dataset") if cfg.get("dataset") else None
    if dataset is not None and not dataset.is_dir():      # named even when the rules do not read it
        raise InputError(dataset, "dataset folder does not exist (a posed RGB-D sequence for the free-space check)")
    views = session.views(dataset)
    refined, report = session.refine_map(mapfile, views=views)
    _write(out_path, "out", lambda: save_map(refined, out_path))
    print_summary(report, library, refusals=refusals)
    print(f"wrote {out_path}")
    if cfg.get("obj_json"):
        from .io.objjson import write_obj_json

        obj_json = _path(cfg, "obj_json")
        _write(obj_json, "obj_json", lambda: write_obj_json(obj_json, refined.objects, refined.data["refobj"]))
        print(f"wrote {obj_json}")
    if cfg.get("render"):
        from .viz import render_before_after

        from .io.mapfile import placed_labels

        rec = refined.data["refobj"]
        render = _path(cfg, "render")
        png = _write(render, "render", lambda: render_before_after(
            mapfile.objects, refined.objects, placed_labels(rec, output=False), render,
            after_refined=placed_labels(rec, output=True)))
        print(f"wrote {png}")
    return refined.data["refobj"]


@hydra.main(version_base=None, config_path="pkg://conceptgraphs_refobj.conf", config_name="refine_app")
def main(cfg: DictConfig) -> None:
    try:
        run(cfg)
    except RefobjError as exc:
        print(f"refine: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    from .hydra_cli import run_app

    run_app("refine", main, "refine_app")
