"""The experiment grid: config composition for every method and launcher, real cached runs on a
small synthetic scene, and the aggregate tables and figures made from them."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_module

from conceptgraphs_refobj.config import build_stage

ROOT = Path(__file__).resolve().parents[1]
METHODS = sorted(p.stem for p in (ROOT / "conf" / "method").glob("*.yaml"))
LAUNCHERS = {"basic": None, "joblib": "hydra_plugins.hydra_joblib_launcher",
             "submitit_local": "hydra_plugins.hydra_submitit_launcher",
             "submitit_slurm": "hydra_plugins.hydra_submitit_launcher",
             "ray": "hydra_plugins.hydra_ray_launcher"}
SMALL = ["scene=room0_like", "frames=60", "scale=0.3"]


def compose_exp(overrides, hydra_cfg=False):
    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        return compose(config_name="experiment", overrides=list(overrides), return_hydra_config=hydra_cfg)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_composes_into_a_stage(method):
    cfg = compose_exp([f"method={method}"])
    assert cfg.method_name == method
    if method == "baseline":
        assert cfg.refine.enabled is False
    else:
        stage = build_stage(cfg.refine)
        assert stage.registrars
        plan = [(r.name, r.voxel_size) for r in stage.strategy.schedule(stage.registrars, extent=1.0)]
        if method.startswith(("fpfh_", "predator_")):
            family, voxel = method.split("_")
            assert plan == [(family, float(voxel))]
        if method == "combined":
            assert plan == [("fpfh", 0.02), ("fpfh", 0.1), ("predator", 0.025), ("predator", 0.08)]
        if method in ("ours", "ours_norepair"):
            assert stage.strategy.mode == "best_of"
            assert (stage.absorb, stage.split) == ((True, True) if method == "ours" else (False, False))
        else:
            assert stage.strategy.mode == "first_accept" and stage.verifier.policy.name == "threshold"
            assert stage.verifier.fitness_threshold == 0.7


@pytest.mark.parametrize("overrides,match", [
    (["stride=0"], "stride must be >= 1, got 0"),
    (["eval_voxel=-1"], "eval_voxel must be > 0"),
    (["refine.dataset=/elsewhere"], "refine.dataset is not read by the experiment"),
    (["refs=/a", "refine.refs=/b"], "disagree: give the library once"),
])
def test_what_the_experiment_would_ignore_or_trip_on_is_refused_first(tmp_path, overrides, match):
    """`stride=0` was a traceback; `refine.dataset=` and a second library in `refine.refs=` were
    silently ignored (the grid's cells then measured something other than asked)."""
    from conceptgraphs_refobj.errors import ConfigError
    from conceptgraphs_refobj.experiment import run_job

    with pytest.raises(ConfigError, match=match):
        run_job(compose_exp([*SMALL, f"work_dir={tmp_path}", *overrides]))
    assert not any(tmp_path.iterdir())                     # refused before any work


@pytest.mark.parametrize("launcher", sorted(LAUNCHERS))
def test_the_sweep_composes_with_every_launcher(launcher):
    plugin = LAUNCHERS[launcher]
    if plugin and importlib.util.find_spec(plugin) is None:
        extra = "ray" if launcher == "ray" else "cluster"
        pytest.skip(f"{plugin} is not installed (pip install 'conceptgraphs_refobj[{extra}]')")
    over = [] if launcher == "basic" else [f"hydra/launcher={launcher}"]
    cfg = compose_exp([*over, "method=fpfh_0.10", "stride=8"], hydra_cfg=True)
    target = cfg.hydra.launcher._target_
    expected = {"basic": "BasicLauncher", "joblib": "JoblibLauncher", "submitit_local": "LocalLauncher",
                "submitit_slurm": "SlurmLauncher", "ray": "RayLauncher"}[launcher]
    assert target.endswith(expected)
    from omegaconf import OmegaConf

    assert "job.num" in OmegaConf.to_container(cfg.hydra.sweep, resolve=False)["subdir"]  # a folder per job


def run_sweep(work: Path, *extra, check=True):
    p = subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.experiment", "-m", *SMALL, f"work_dir={work}",
                        *extra], capture_output=True, text=True, timeout=900, cwd=work.parent)
    if check:
        assert p.returncode == 0, p.stderr[-3000:]
    return p


@pytest.fixture(scope="module")
def grid(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("exp") / "work"
    run_sweep(work, "stride=4,8", "method=baseline,fpfh_0.10")
    return work


def test_sweep_writes_one_result_per_cell(grid):
    rows = [json.loads(p.read_text()) for p in sorted((grid / "results").glob("*.json"))]
    assert {(r["stride"], r["method"]) for r in rows} == {(s, m) for s in (4, 8) for m in ("baseline", "fpfh_0.10")}
    # every distinct prediction has its own metrics (method names contain dots)
    assert len({r["pred"] for r in rows}) == len(list((grid / "metrics").glob("*.json"))) == 4
    for r in rows:
        assert 0 <= r["miou"] <= 1 and 0 <= r["giou"] <= 1 and r["n_gt"] > 0
    base = {r["stride"]: r for r in rows if r["method"] == "baseline"}
    for r in rows:
        assert r["map"] == base[r["stride"]]["map"]            # methods share the stride's cached map
        if r["method"] == "baseline":
            assert r["pred"] == r["map"] and r["placed"] == 0


def test_rerun_only_does_what_changed(grid):
    maps = {p: p.stat().st_mtime_ns for p in (grid / "maps").glob("*.pkl.gz")}
    refined = {p: p.stat().st_mtime_ns for p in (grid / "refined").glob("*.pkl.gz")}
    run_sweep(grid, "stride=4,8", "method=baseline,fpfh_0.10")
    assert {p: p.stat().st_mtime_ns for p in (grid / "maps").glob("*.pkl.gz")} == maps
    assert {p: p.stat().st_mtime_ns for p in (grid / "refined").glob("*.pkl.gz")} == refined
    # a changed refine setting refines again, from the cached map
    results = set((grid / "results").glob("*.json"))
    run_sweep(grid, "stride=8", "method=fpfh_0.10", "refine.acceptance.fitness_threshold=0.8")
    now = set((grid / "refined").glob("*.pkl.gz"))
    assert len(now - set(refined)) == 1
    assert len(set((grid / "results").glob("*.json")) - results) == 1        # a new row, the old one kept
    assert {p: p.stat().st_mtime_ns for p in (grid / "maps").glob("*.pkl.gz")} == maps


def test_joblib_launcher_runs_the_jobs_in_parallel_processes(grid):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    p = run_sweep(grid, "stride=4,8", "method=baseline", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    assert "Joblib" in p.stdout + p.stderr
    assert len(list((grid / "results").glob("*__baseline__*.json"))) == 2


def test_aggregate_writes_tables_and_figures(grid, tmp_path):
    cell = [f for f in (grid / "results").glob("*.json")
            if (lambda r: (r["stride"], r["method"]))(json.loads(f.read_text())) == (8, "fpfh_0.10")]
    if len(cell) < 2:        # run alone (not after the rerun test): give the cell its second configuration
        run_sweep(grid, "stride=8", "method=fpfh_0.10", "refine.acceptance.fitness_threshold=0.8")
    out = tmp_path / "report"
    p = subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.aggregate", f"work_dir={grid}", f"out={out}"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    t1 = (out / "table1.md").read_text()
    assert "room0_like stride 4" in t1 and "room0_like stride 8" in t1
    lines = {l.split("|")[1].strip(): l for l in t1.splitlines() if l.startswith("| ") and "method" not in l}
    assert set(lines) == {"baseline", "fpfh_0.10"} and all(l.count("/") == 2 for l in lines.values())
    with open(out / "table2.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 and all(float(r["giou"]) >= 0 for r in rows)
    assert "several configurations; using the latest" in p.stderr       # fpfh_0.10 stride 8 was rerun at 0.8
    results = {}
    for f in sorted((grid / "results").glob("*.json"), key=lambda f: f.stat().st_mtime):
        r = json.loads(f.read_text())
        results[(r["stride"], r["method"])] = r                            # the latest per cell
    for r in rows:           # the table holds the jobs' numbers, not something else
        assert abs(float(r["miou"]) - results[(int(r["stride"]), r["method"])]["miou"]) < 1e-9
    assert (out / "fig8_room0_like.png").stat().st_size > 10_000
    assert (out / "overlap_room0_like_s4_fpfh_0.10.png").stat().st_size > 10_000


def test_aggregate_without_results_is_a_clear_error(tmp_path):
    p = subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.aggregate", f"work_dir={tmp_path}"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "no experiment results here" in p.stderr


def test_a_changed_library_refines_again_and_a_changed_scene_maps_again(grid, tmp_path):
    """The grid's caches are keyed by content: an edited reference library re-runs the refine
    stage only, an edited scene (a user's folder: names, sizes, mtimes) re-runs the mapping.
    The jobs run in-process (`run_job` on the composed config): the process is not what is tested."""
    import shutil

    from conceptgraphs_refobj.experiment import run_job

    rendered = next((grid / "scenes").iterdir())
    scene = tmp_path / "my_scene"
    shutil.copytree(rendered, scene)
    manifest = scene / "refs" / "refs.yaml"                # the table alone: what is cached is tested, not the stage
    lib = yaml.safe_load(manifest.read_text())
    lib["references"] = [e for e in lib["references"] if e["id"] == "table"]
    manifest.write_text(yaml.safe_dump(lib, sort_keys=False))
    work = tmp_path / "work"

    def run(method="fpfh_0.10"):
        run_job(compose_exp([f"scene={scene}", "stride=8", f"method={method}", f"work_dir={work}", "progress=false"]))
        return ({p.name: p.stat().st_mtime_ns for p in (work / "maps").glob("*.pkl.gz")},
                {p.name: p.stat().st_mtime_ns for p in (work / "refined").glob("*.pkl.gz")})

    maps, refined = run()
    assert len(maps) == 1 and len(refined) == 1
    with open(scene / "refs" / "refs.yaml", "a") as fh:
        fh.write("# edited\n")
    maps2, refined2 = run()
    assert maps2 == maps and len(set(refined2) - set(refined)) == 1
    frame = sorted((scene / "results").glob("depth*"))[0]
    os.utime(frame, ns=(frame.stat().st_atime_ns, frame.stat().st_mtime_ns + 10**9))
    maps3, _ = run("baseline")                             # the mapping alone
    assert len(set(maps3) - set(maps)) == 1


def test_a_scene_path_names_its_run_folder_under_the_work_dir(tmp_path):
    """Hydra's run folder is named after the scene's last path component: `scene=../../x` made
    it `<work_dir>/runs/../../x_s4_ours`, outside the work folder (Hydra writes its config there
    before the job starts, so even a refused scene left it behind)."""
    launch = tmp_path / "a" / "b"
    launch.mkdir(parents=True)
    p = subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.experiment", "scene=../../no_such_scene",
                        "work_dir=work", "method=baseline"], capture_output=True, text=True, timeout=300, cwd=launch)
    assert p.returncode == 2 and "no_such_scene" in p.stderr, p.stderr[-2000:]
    assert sorted(q.name for q in launch.iterdir()) == ["work"]           # nothing written beside the work folder
    assert [q.name for q in (launch / "work" / "runs").iterdir()] == ["no_such_scene_s4_baseline"]
    from conceptgraphs_refobj.conf import leaf

    assert [leaf(s) for s in ("/data/my room", "/", "..", "room0_like")] == ["my_room", "scene", "scene", "room0_like"]
