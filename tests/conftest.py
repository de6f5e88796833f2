"""Shared fixtures: real files on disk, the real offline embedder, the real example scene (the plain
helpers they are built from are in support.py)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from omegaconf import OmegaConf

from support import SHARED, make_object, tree_changes, tree_snapshot

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
# under pytest-xdist, each worker runs Open3D's parallel loops (normals, FPFH) on its share of the
# cores, as the stage's own worker processes do (`stage.search._worker_init`): N workers would
# otherwise each start a thread per core. Results do not depend on it (bit for bit).
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    from conceptgraphs_refobj.stage.search import threads_per_worker

    o3d.utility.set_max_threads(threads_per_worker(int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))

# the folder the session checks stays unchanged (../shared; a test of the check points it elsewhere)
READ_ONLY = Path(os.environ.get("REFOBJ_TEST_READ_ONLY_DIR", str(SHARED)))


@pytest.fixture(scope="session", autouse=True)
def shared_is_read_only():
    """../shared is read-only data: the session fails if anything under it changed while it ran
    (each pytest-xdist worker checks its own run)."""
    if not READ_ONLY.is_dir():
        yield
        return
    before = tree_snapshot(READ_ONLY)
    yield
    changes = tree_changes(before, tree_snapshot(READ_ONLY))
    if changes:
        pytest.fail(f"the tests changed {READ_ONLY}, which must stay read-only: {'; '.join(changes[:20])}",
                    pytrace=False)


@pytest.fixture(scope="session")
def embedder():
    from conceptgraphs_refobj.embed.sentence import SentenceEmbedder

    return SentenceEmbedder()


@pytest.fixture(scope="session")
def example_dir(tmp_path_factory) -> Path:
    from conceptgraphs_refobj.synth.example import build_example

    return build_example(tmp_path_factory.mktemp("example"), seed=0)


@pytest.fixture(scope="session")
def table_refs(example_dir, tmp_path_factory) -> Path:
    """The example's library cut to its dining table (one candidate, object 3; seven
    registrations): for the tests of what surrounds a real refine (layouts, hosts, files,
    caches, the command line), which need a real placement, not the chair's look-alike
    decisions (two chairs and a same-class distractor: 27 of the example's 41 registrations)."""
    from support import TABLE, library_part

    return library_part(example_dir / "refs", tmp_path_factory.mktemp("lib") / "table", TABLE)


@pytest.fixture(scope="session")
def furniture_refs(example_dir, tmp_path_factory) -> Path:
    """The example's library cut to its table and sofa (objects 3 and 4), for the tests that
    need two placements."""
    from support import FURNITURE, library_part

    return library_part(example_dir / "refs", tmp_path_factory.mktemp("lib") / "furniture", FURNITURE)


@pytest.fixture()
def example_copy(example_dir, tmp_path) -> Path:
    dst = tmp_path / "ex"
    shutil.copytree(example_dir, dst)
    return dst


@pytest.fixture(scope="session")
def refined_example(example_dir, tmp_path_factory):
    """The refine job run once, in-process, on a copy of the example with the default config
    (plus `obj_json=`): the tests that only read its outputs share this one run."""
    import hashlib
    from types import SimpleNamespace

    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj.refine import run

    ex = tmp_path_factory.mktemp("refined") / "ex"
    shutil.copytree(example_dir, ex)
    out, obj_json = ex / "out.pkl.gz", ex / "obj.json"
    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        cfg = compose(config_name="refine_app", overrides=[f"map={ex / 'map.pkl.gz'}", f"refs={ex / 'refs'}",
                                                             f"out={out}", "progress=false", f"obj_json={obj_json}"])
    record = run(cfg)
    sha = hashlib.sha256((ex / "map.pkl.gz").read_bytes()).hexdigest()
    return SimpleNamespace(dir=ex, record=record, out=out, obj_json=obj_json, input_sha=sha,
                           source_sha=hashlib.sha256((example_dir / "map.pkl.gz").read_bytes()).hexdigest())


@pytest.fixture()
def alidev_map_data():
    rng = np.random.default_rng(1)
    objs = [make_object(rng.uniform(0, 1, (200, 3)), "chair", rng), make_object(rng.uniform(2, 3, (150, 3)), "table", rng)]
    return {"objects": objs, "cfg": {"downsample_voxel_size": 0.01, "dataset_root": "data"},
            "class_names": ["chair", "table"], "class_colors": {"0": [1, 0, 0], "1": [0, 1, 0]},
            "edges": [{"obj1_index": 0, "obj2_index": 1, "rel_type": "next to", "num_detections": 2}]}


@pytest.fixture()
def main_map_data(alidev_map_data):
    data = dict(alidev_map_data)
    rng = np.random.default_rng(2)
    data["bg_objects"] = {"wall": make_object(rng.uniform(0, 5, (300, 3)), "wall", rng, is_background=True),
                          "floor": None}
    data["cfg"] = OmegaConf.create({"downsample_voxel_size": 0.025, "spatial_sim_type": "overlap",
                                    "nested": {"list": [1, 2, "x"], "flag": True}})
    return data


@pytest.fixture()
def one_torch_thread():
    """One intra-op torch thread (restored after): much faster than two on a loaded 2-core machine."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# The longest test files first, longest to shortest (measured: `pytest -n auto --dist loadfile
# --junitxml`, per file, 2026-12-21): `make test` runs files whole on each worker (`--dist
# loadfile`), so a long file collected last keeps one core busy while the other has nothing left
# to do. Files not listed (each under 20 s) follow in their usual order.
LONGEST_FIRST = ("test_scannet_cases.py", "test_stage_speedups.py", "test_host_pipeline.py", "test_experiment.py",
                 "test_real_scan.py", "test_registration.py", "test_refine_job.py", "test_predator.py",
                 "test_hostile_input.py", "test_repair.py", "test_synth_pipeline.py", "test_predator_parity.py",
                 "test_embedder.py", "test_real_maps.py", "test_upstream_real.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).name, len(LONGEST_FIRST)))  # stable: files stay whole
