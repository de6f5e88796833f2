"""The card's command: `python -m conceptgraphs.slam.rerun_realtime_mapping +refine=on`.

Embedded pipeline (no upstream installed): phases in the host's order, the stage exactly once
between fusion and captioning, outputs named as upstream names them and carrying the
refinement, and `refine=off` byte-identical to a run without the stage. Upstream path: the
hooks on a stand-in module that calls what upstream's `main()` calls (the real upstream module
is driven by tests/test_upstream_real.py where its snapshots exist).
"""

from __future__ import annotations

import gzip
import importlib
import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_module

from conceptgraphs_refobj.errors import ConfigError, InputError
from conceptgraphs_refobj.pipeline import run_pipeline

ROOT = Path(__file__).resolve().parents[1]
STANDIN = Path(__file__).resolve().parent / "upstream_standin"
SMALL = ["stride=8", "progress=false", "generate_missing.frames=120", "generate_missing.scale=0.5"]


def embedded_cfg(root: Path, overrides=()):
    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        return compose(config_name="embedded_mapping",
                       overrides=[f"dataset_root={root}", *SMALL, *overrides])


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory) -> Path:
    """The embedded default scene, rendered by the pipeline itself (generate_missing)."""
    from conceptgraphs_refobj.pipeline import ensure_dataset

    root = tmp_path_factory.mktemp("cg_data")
    ensure_dataset(embedded_cfg(root))
    return root


@pytest.fixture(scope="module")
def refined_run(scene_root):
    return run_pipeline(embedded_cfg(scene_root, ["+refine=on", "refine.progress=false", "exp_suffix=on"]))


def _load(path: Path) -> dict:
    with gzip.open(path, "rb") as fh:
        return pickle.load(fh)


def test_stage_runs_once_between_fusion_and_captions(refined_run):
    assert refined_run.events == ["frames", "refine", "captions", "save"]
    assert refined_run.pcd_path.name == "pcd_on.pkl.gz" and refined_run.obj_json_path.name == "obj_json_on.json"
    assert refined_run.pcd_path.parent == refined_run.exp_dir and refined_run.exp_dir.parts[-2:] == ("exps", "on")


def test_saved_map_and_scene_graph_carry_the_refinement(refined_run):
    report = refined_run.report
    assert report is not None and report.placements, "the default scene has chairs/table/sofa to place"
    data = _load(refined_run.pcd_path)
    placed = {p["object_index"]: p for p in data["refobj"]["placements"]}
    assert set(placed) == {d.object_index for d in report.placements}
    for d in report.placements:
        np.testing.assert_allclose(data["objects"][d.object_index]["pcd_np"], d.points)
        assert data["objects"][d.object_index]["consolidated_caption"]      # captions ran after the stage
    assert "refine" not in data["cfg"]
    graph = json.loads(refined_run.obj_json_path.read_text())
    assert len(graph) == len(data["objects"])
    for idx, p in placed.items():
        entry = graph[f"object_{idx + 1}"]["reference"]
        assert entry["id"] == p["ref_id"] and entry["label"] == p["ref_label"]
        assert "description" in entry and isinstance(entry["affordances"], list) and entry["fitness"] >= 0.9
    untouched = [k for i, k in enumerate(graph) if i not in placed]
    assert all("reference" not in graph[k] for k in untouched)


def test_refine_off_is_byte_identical_to_no_stage(scene_root, tmp_path):
    outs = {}
    for name, extra in (("none", []), ("off", ["+refine=off"])):
        run = run_pipeline(embedded_cfg(scene_root, ["exp_suffix=cmp", *extra]))
        assert run.events == ["frames", "captions", "save"] and run.report is None
        outs[name] = (run.pcd_path.read_bytes(), run.obj_json_path.read_bytes())
        shutil.move(str(run.exp_dir), str(tmp_path / name))
    assert outs["none"] == outs["off"]


def test_refine_as_plain_string_fails_loudly(scene_root):
    from omegaconf import OmegaConf

    cfg = embedded_cfg(scene_root)
    OmegaConf.set_struct(cfg, False)
    cfg.refine = "on"
    with pytest.raises(ConfigError, match="did not find the 'refine' config group"):
        run_pipeline(cfg)


def test_a_bad_summary_setting_stops_the_host_run_before_any_work(tmp_path):
    """`refine.summary_refusals` is checked before the dataset is read or mapped, not when the
    summary is printed at the end (the folder here holds no sequence: no other error comes first)."""
    with pytest.raises(ConfigError, match="summary_refusals must be"):
        run_pipeline(embedded_cfg(tmp_path, ["scene_id=office7", "+refine=on", "refine.summary_refusals=many"]))


def test_the_stages_embedder_overrides_hold_in_the_embedded_pipeline(scene_root, tmp_path):
    """`refine.embedder.*` configures the one text model the pipeline shares between mapping
    and the stage (the pipeline used to build its own default model and drop the override)."""
    from conceptgraphs_refobj.errors import RefobjError

    with pytest.raises(RefobjError, match="does not exist"):
        run_pipeline(embedded_cfg(scene_root, ["+refine=on", "refine.progress=false", "exp_suffix=emb",
                                               f"refine.embedder.model_path={tmp_path / 'no_model'}"]))


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="no sequence here"):
        run_pipeline(embedded_cfg(tmp_path, ["scene_id=office7"]))


def test_card_command_runs_embedded_when_upstream_is_absent(scene_root):
    env = dict(os.environ, CONCEPTGRAPHS_REFOBJ_HOST="auto")
    p = subprocess.run([sys.executable, "-m", "conceptgraphs.slam.rerun_realtime_mapping", "+refine=on",
                        f"dataset_root={scene_root}", *SMALL, "stride=24", "exp_suffix=cli", "refine.progress=false",
                        "refine.render_png=true", "refine.summary_refusals=0", f"hydra.run.dir={scene_root}/hydra"],
                       capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    exp = scene_root / "room0_like" / "exps" / "cli"
    assert "phases: frames -> refine -> captions -> save" in p.stdout
    assert "more candidates refused" in p.stdout and " rejected: " not in p.stdout  # summary_refusals=0: counted only
    assert (exp / "pcd_cli.pkl.gz").exists() and (exp / "obj_json_cli.json").exists()
    assert (exp / "refine_before_after.png").stat().st_size > 10_000


def test_rerun_logging_writes_a_recording(refined_run, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is the optional [viz] extra")
    from conceptgraphs_refobj.io.mapfile import load_map
    from conceptgraphs_refobj.viz_rerun import log_refinement

    after = load_map(refined_run.pcd_path).objects
    path = log_refinement(after, after, refined_run.report, save=tmp_path / "r.rrd")
    assert path.exists() and path.stat().st_size > 10_000


def test_rerun_missing_gives_the_install_hint(refined_run, monkeypatch):
    from conceptgraphs_refobj.viz_rerun import log_refinement

    monkeypatch.setitem(sys.modules, "rerun", None)      # what Python does when the package is absent
    with pytest.raises(ConfigError, match=r"pip install 'conceptgraphs_refobj\[viz\]'"):
        log_refinement([], [], refined_run.report)


# -- upstream path ---------------------------------------------------------------------------
@pytest.fixture()
def standin(monkeypatch):
    monkeypatch.syspath_prepend(str(STANDIN))
    for name in [m for m in sys.modules if m == "conceptgraph" or m.startswith("conceptgraph.")]:
        monkeypatch.delitem(sys.modules, name)
    module = importlib.import_module("conceptgraph.slam.rerun_realtime_mapping")
    module.CALLS.clear()
    return module


def standin_cfg(example_dir: Path, out: Path, overrides=(), refs: Path | None = None):
    from hydra import initialize_config_dir

    refine = [f"refine.refs={refs or example_dir / 'refs'}", "refine.progress=false"] if overrides else []
    with initialize_config_dir(config_dir=str(STANDIN / "conceptgraph" / "hydra_configs"), version_base=None):
        return compose(config_name="rerun_realtime_mapping",
                       overrides=[f"input_map={example_dir / 'map.pkl.gz'}", f"exp_out_path={out}",
                                  *overrides, *refine])


def test_upstream_hooks_run_the_stage_once_before_captions(standin, example_dir, furniture_refs, tmp_path):
    from conceptgraphs_refobj.upstream import install_hooks

    hook = install_hooks(standin)
    cfg = standin_cfg(example_dir, tmp_path, ["+refine=on"], refs=furniture_refs)
    objects = standin.run(cfg)
    assert hook.calls == 1 and hook.trigger == "consolidate_captions"
    assert standin.CALLS.count("consolidate_captions") == len(objects)
    placed = {d.object_index: d for d in hook.report.placements}
    assert set(placed) == {3, 4}                                       # the example's table and sofa
    for i, d in placed.items():                                        # refined in place, same dicts
        np.testing.assert_allclose(np.asarray(objects[i]["pcd"].points), d.points)
    saved = _load(tmp_path / "pcd_r_mapping.pkl.gz")
    assert {p["object_index"] for p in saved["refobj"]["placements"]} == set(placed)
    graph = json.loads((tmp_path / "obj_json_r_mapping.json").read_text())
    assert {int(k.split("_")[1]) - 1 for k, v in graph.items() if "reference" in v} == set(placed)


def test_upstream_hooks_without_refine_change_nothing(standin, example_dir, tmp_path):
    from conceptgraphs_refobj.upstream import install_hooks

    outs = []
    for sub, overrides in (("no_stage", []), ("hooked_off", ["+refine=off"])):
        if sub == "hooked_off":
            install_hooks(standin)
        standin.run(standin_cfg(example_dir, tmp_path / sub, overrides))
        with gzip.open(tmp_path / sub / "pcd_r_mapping.pkl.gz", "rb") as fh:
            outs.append((fh.read(), (tmp_path / sub / "obj_json_r_mapping.json").read_bytes()))
    data = [pickle.loads(o[0]) for o in outs]
    assert "refobj" not in data[1] and outs[0][1] == outs[1][1]
    for a, b in zip(data[0]["objects"], data[1]["objects"]):
        np.testing.assert_array_equal(a["pcd_np"], b["pcd_np"])


def test_card_command_picks_upstream_and_sweeps_refine_parameters(example_dir, furniture_refs, tmp_path):
    """With upstream importable (the stand-in on the path) the card's command runs upstream's
    main() with the stage hooked in (its outputs, `pcd_r_mapping.pkl.gz`, carry the record), and
    a Hydra multirun sweeps a refine parameter against the host's own config."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(STANDIN), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-m", "conceptgraphs.slam.rerun_realtime_mapping", "-m", "+refine=on",
                        "refine.matcher.min_points=30,7000", f"input_map={example_dir / 'map.pkl.gz'}",
                        "exp_out_path=${hydra:sweep.dir}/${hydra:sweep.subdir}", f"refine.refs={furniture_refs}",
                        "refine.progress=false", f"hydra.sweep.dir={tmp_path}/sweep"],
                       capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    placed = [len(_load(tmp_path / "sweep" / str(k) / "pcd_r_mapping.pkl.gz")["refobj"]["placements"]) for k in (0, 1)]
    assert placed == [2, 1]         # the table's 6,909 points are too few a candidate at min_points=7000


def test_a_folder_holding_other_files_is_not_rendered_into(tmp_path):
    """The embedded scene is rendered into a missing or empty folder only: one holding other
    files (no traj.txt) is named, and left as it was (rendering into it ended in a raw OSError)."""
    folder = tmp_path / "room0_like"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine\n")
    with pytest.raises(InputError, match="holds files but no sequence"):
        run_pipeline(embedded_cfg(tmp_path, ["scene_id=room0_like"]))
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]
