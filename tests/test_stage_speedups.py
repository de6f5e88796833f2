"""The stage's speed-ups change nothing but speed: disk cache, in-memory caches, worker processes,
extent-relative voxels and the consensus stop (real registrations on the example map; the cache
and consensus tests with its table and sofa only, `furniture_refs`)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import yaml
from hydra import compose, initialize_config_module

from conceptgraphs_refobj.config import build_stage, load_stage_library
from conceptgraphs_refobj.io.mapfile import load_map


def stage_cfg(overrides=()):
    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        return compose(config_name="refine_app", overrides=["map=m", "refs=r", "out=o", "progress=false", *overrides])


def run(example, overrides=(), embedder=None, refs=None):
    cfg = stage_cfg(overrides)
    mapfile = load_map(example / "map.pkl.gz")
    library = load_stage_library(cfg, refs or example / "refs")
    report = build_stage(cfg, embedder=embedder).run(mapfile.scene_objects(), library, map_voxel=0.02)
    return report


def signature(report) -> list:
    return [(d.ref.id, d.object_index, d.accepted, d.reason, d.attempts,
             None if d.T_map_ref is None else np.asarray(d.T_map_ref).round(12).tobytes()) for d in report.decisions]


@pytest.fixture(scope="module")
def disk_cached(example_dir, furniture_refs, embedder, tmp_path_factory):
    """One cold and one warm run with a disk cache, shared by the cache tests."""
    cache = tmp_path_factory.mktemp("features") / "features"
    cold = run(example_dir, [f"cache_dir={cache}"], embedder, furniture_refs)
    n_files = len(list(cache.iterdir()))
    warm = run(example_dir, [f"cache_dir={cache}"], embedder, furniture_refs)
    return cache, cold, warm, n_files


def test_cached_and_uncached_runs_give_identical_maps(example_dir, furniture_refs, embedder, disk_cached):
    cache, cold, warm, n_files = disk_cached
    plain = run(example_dir, ["registrar.cache=false"], embedder, furniture_refs)
    assert n_files > 0 and len(list(cache.iterdir())) == n_files          # the warm run only read
    assert len(plain.placements) == 2
    assert signature(plain) == signature(cold) == signature(warm)
    for a, b in zip(cold.placements, warm.placements):
        np.testing.assert_array_equal(a.points, b.points)
    for a, b in zip(plain.placements, warm.placements):
        np.testing.assert_array_equal(a.points, b.points)


def test_cache_is_invalidated_by_a_parameter_or_a_reference_file_change(example_copy, embedder, disk_cached,
                                                                       tmp_path):
    import shutil

    from support import FURNITURE, library_part

    cache = tmp_path / "features"
    shutil.copytree(disk_cached[0], cache)             # the example's entries (example_copy: the same files)
    first = {p.name for p in cache.iterdir()}
    refs = library_part(example_copy / "refs", tmp_path / "furniture", FURNITURE)
    run(example_copy, [f"cache_dir={cache}", "registrar.feature_radius_factor=5.5"], embedder, refs)
    second = {p.name for p in cache.iterdir()}
    new_fpfh = {n for n in second - first if n.startswith("fpfh-")}
    assert new_fpfh and not {n for n in second - first if n.startswith(("icp-", "scorer-"))}
    # edit one reference model on disk: its entries are recomputed under new keys
    manifest = yaml.safe_load((refs / "refs.yaml").read_text())["references"]
    model = refs / manifest[0]["file"]
    mesh = trimesh.load(model, force="mesh")
    mesh.apply_scale(1.02)
    model.unlink()                                     # (a link into example_copy's library: replaced, not written through)
    mesh.export(model)
    run(example_copy, [f"cache_dir={cache}"], embedder, refs)
    third = {p.name for p in cache.iterdir()}
    kinds = {n.split("-")[0] for n in third - second}
    assert {"fpfh", "icp", "scorer"} <= kinds


def test_relative_voxels_follow_the_reference_extent():
    from conceptgraphs_refobj.registration.fpfh import FPFHRegistrar
    from conceptgraphs_refobj.strategy import Strategy

    regs = [FPFHRegistrar(voxel_size=v) for v in (0.04, 0.03, 0.05)]
    s = Strategy(voxel_mode="relative", min_voxel=0.015, max_voxel=0.12)
    assert [r.voxel_size for r in s.schedule(regs, extent=1.0)] == [0.04, 0.03, 0.05]
    assert [r.voxel_size for r in s.schedule(regs, extent=2.0)] == [0.08, 0.06, 0.1]
    assert [r.voxel_size for r in s.schedule(regs, extent=0.3)] == [0.015]       # clipped, then deduplicated
    assert [r.voxel_size for r in Strategy().schedule(regs, extent=2.0)] == [0.04, 0.03, 0.05]   # fixed
    with pytest.raises(ValueError, match="voxel_mode"):
        Strategy(voxel_mode="auto")


def test_consensus_stop_ends_the_schedule_early_and_keeps_the_pose(example_dir, furniture_refs, embedder):
    full = run(example_dir, ["strategy.consensus_stop=false", "strategy.stop_quality=null"], embedder, furniture_refs)
    quick = run(example_dir, ["strategy.consensus_stop=true", "strategy.stop_quality=null"], embedder, furniture_refs)
    assert quick.n_attempts < full.n_attempts
    by_pair = {(d.ref.id, d.object_index): d for d in full.placements}
    assert len(quick.placements) == len(full.placements) == 2
    for d in quick.placements:
        ref = by_pair[(d.ref.id, d.object_index)]
        R = np.asarray(d.T_map_ref)[:3, :3].T @ np.asarray(ref.T_map_ref)[:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < 2.0


def test_benchmark_workload_has_its_references_and_truth(tmp_path):
    from scipy.spatial import cKDTree

    from conceptgraphs_refobj.io.references import load_library
    from conceptgraphs_refobj.synth.workload import build_workload

    out = build_workload(tmp_path / "w", rooms=2, objects_per_room=24, seed=0)
    objects = load_map(out / "map.pkl.gz").objects
    assert len(objects) == 2 * (24 + 3)                                  # + floor and two walls per room
    lib = load_library(out / "refs", seed=0)
    truth = yaml.safe_load((out / "truth.yaml").read_text())["placements"]
    assert len(lib) == 10 and len(truth) == 40                           # 10 references x 2 instances x 2 rooms
    refs = {r.id: r for r in lib}
    for t in truth[:6]:                                                  # the true pose puts the model on its object
        placed = (np.asarray(t["T_map_ref"])[:3, :3] @ refs[t["ref_id"]].points.T).T + np.asarray(t["T_map_ref"])[:3, 3]
        d, _ = cKDTree(placed).query(objects[t["object_index"]]["pcd_np"])
        assert np.median(d) < 0.02


def test_a_corrupt_cache_entry_is_recomputed(example_dir, furniture_refs, embedder, disk_cached, tmp_path):
    import shutil

    source, first, _, _ = disk_cached
    cache = tmp_path / "features"
    shutil.copytree(source, cache)
    entries = sorted(cache.iterdir())
    entries[0].write_bytes(b"PK\x03\x04 half a file")            # a truncated copy
    entries[1].write_bytes(b"")
    again = run(example_dir, [f"cache_dir={cache}"], embedder, furniture_refs)
    assert signature(again) == signature(first)
    assert entries[0].stat().st_size > 100 and entries[1].stat().st_size > 100   # replaced


def test_worker_count_gives_byte_identical_map_files(refined_example, tmp_path):
    """The saved map, not just its content: two worker processes write the bytes one wrote
    (`refined_example` is the default job on the same map: `workers: auto` keeps its few pairs
    in one process)."""
    import hashlib

    from conceptgraphs_refobj.refine import run as job
    from support import compose_app

    ex = refined_example.dir
    out = tmp_path / "w2.pkl.gz"
    job(compose_app([f"map={ex / 'map.pkl.gz'}", f"refs={ex / 'refs'}", f"out={out}", "progress=false", "workers=2"]))
    assert hashlib.sha256(out.read_bytes()).hexdigest() == hashlib.sha256(refined_example.out.read_bytes()).hexdigest()
    assert len(load_map(out).data["refobj"]["placements"]) == 4


def test_each_worker_runs_open3d_on_its_share_of_the_cores():
    """Open3D's normals and FPFH run on all the cores whatever OMP_NUM_THREADS says; a worker
    of a pool of N runs them on its share (the usable cores over N, at least one), so N workers
    do not run N times the threads the machine has. This process keeps its own setting. The
    thread count changes no bit: one FPFH registration (normals, features, RANSAC, ICP) on one
    thread and on two gives the same transform."""
    import open3d as o3d

    from conceptgraphs_refobj.registration.fpfh import FPFHRegistrar
    from conceptgraphs_refobj.stage.search import Pool, usable_cores
    from conceptgraphs_refobj.synth.trials import make_trial

    here = o3d.utility.get_max_threads()
    with Pool(2) as pool:
        pool.start()
        seen = {pool.executor.submit(o3d.utility.get_max_threads).result() for _ in range(4)}
    assert seen == {max(1, usable_cores() // 2)}
    assert o3d.utility.get_max_threads() == here
    trial, poses = make_trial("chair", 0), []
    try:
        for threads in (1, 2):
            o3d.utility.set_max_threads(threads)
            poses.append(FPFHRegistrar().register(trial.reference, trial.observed, seed=0).transformation)
    finally:
        o3d.utility.set_max_threads(here)
    assert np.array_equal(poses[0], poses[1])


def test_each_pair_task_is_timed_where_it_ran(example_dir, furniture_refs, embedder, monkeypatch):
    """`RefineReport.pair_times` (what `bench/pool_timeline.py` reads): one entry per pair, in
    the process that computed it (this one with one worker; the pool's two processes, which the
    runner starts before it prepares the pairs, with `workers=2`), within the run; the decisions
    are the same either way, and the saved record carries no timing."""
    import os

    from conceptgraphs_refobj.stage import candidates, search

    events = []
    real_prepare, real_start = candidates.prepare, search.Pool.start
    monkeypatch.setattr(candidates, "prepare", lambda *a, **k: events.append("prepare") or real_prepare(*a, **k))
    monkeypatch.setattr(search.Pool, "start",
                        lambda self: events.append(f"start {self.workers}") or real_start(self))
    one = run(example_dir, ["workers=1"], embedder, furniture_refs)
    assert events == ["prepare"]                  # one process: no pool at all
    events.clear()
    two = run(example_dir, ["workers=2"], embedder, furniture_refs)
    assert events[:2] == ["start 2", "prepare"]   # the processes start first
    assert signature(one) == signature(two)
    for report, here in ((one, True), (two, False)):
        keys = [t[0] for t in report.pair_times]                 # (reference index, object index)
        assert len(keys) == len(set(keys)) == len(report.decisions) >= 2
        assert sorted(k[1] for k in keys) == sorted(d.object_index for d in report.decisions)
        for _, pid, start, end in report.pair_times:
            assert report.started_at <= start <= end
            assert (pid == os.getpid()) == here
    assert "pair_times" not in str(two.refobj_record()) and "started_at" not in str(two.refobj_record())


UNGUARDED = """
from hydra import compose, initialize_config_module
from conceptgraphs_refobj.refine import run
with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
    cfg = compose(config_name="refine_app", overrides={overrides!r})
run(cfg)
print("WROTE", flush=True)
"""


def test_an_unguarded_script_with_workers_falls_back_to_one_process_and_writes_the_same_map(refined_example, tmp_path):
    """A script without the `if __name__ == "__main__":` guard asks for two workers: each
    spawned worker re-runs the script and dies starting its own pool. The stage must not hang
    (it used to, writing the run's data down the dead worker's start pipe): it warns, naming
    the guard, computes in its own process and writes the map one process writes."""
    import hashlib
    import subprocess
    import sys

    ex = refined_example.dir
    out = tmp_path / "unguarded.pkl.gz"
    script = tmp_path / "unguarded.py"
    script.write_text(UNGUARDED.format(overrides=[f"map={ex / 'map.pkl.gz'}", f"refs={ex / 'refs'}", f"out={out}",
                                                  "progress=false", "workers=2"]))
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "WROTE" in proc.stdout
    assert "computing in this process instead" in proc.stderr and '__name__ == "__main__"' in proc.stderr
    assert hashlib.sha256(out.read_bytes()).hexdigest() == hashlib.sha256(refined_example.out.read_bytes()).hexdigest()


def test_workers_auto_starts_a_pool_only_for_a_run_with_many_pairs(monkeypatch):
    """`workers: auto` (the default): one process for a run of a few pairs (a pool of fresh
    processes would still be importing Open3D), the usable cores for a long run under the
    package's own command-line jobs, one process under any other main module (here pytest's:
    spawned workers would import it); a number is used as given; anything else is a config
    error naming the key."""
    from conceptgraphs_refobj.errors import ConfigError
    from conceptgraphs_refobj.stage import runner
    from conceptgraphs_refobj.stage.runner import AUTO_MAX_WORKERS, AUTO_MIN_PAIRS, usable_cores

    stage = build_stage(stage_cfg())
    assert stage.workers == "auto"
    assert not runner.pool_safe() and stage.pool_size(10 * AUTO_MIN_PAIRS) == 1
    monkeypatch.setattr(runner, "pool_safe", lambda: True)       # as under python -m conceptgraphs_refobj.refine
    assert stage.pool_size(AUTO_MIN_PAIRS - 1) == 1
    assert stage.pool_size(AUTO_MIN_PAIRS) == max(1, min(usable_cores(), AUTO_MAX_WORKERS))
    assert build_stage(stage_cfg(["workers=3"])).pool_size(1) == 3
    for bad in ("0", "-2", "many", "1.5", "true"):
        with pytest.raises(ConfigError, match="workers must be a positive number of processes or 'auto'"):
            build_stage(stage_cfg([f"workers={bad}"]))
