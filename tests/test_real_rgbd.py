"""The mapper on the real posed RGB-D sequence of the shared test data (skips without it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conceptgraphs_refobj.io.mapfile import load_map
from conceptgraphs_refobj.io.redwood import load_redwood_sequence
from conceptgraphs_refobj.map import build_map
from conceptgraphs_refobj.mapping.mapper import DepthEdgeSegmenter, Mapper, MapperConfig

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "rgbd_livingroom_5frames"


@pytest.fixture(scope="module")
def seq():
    if not DATA.exists():
        pytest.skip(f"shared test data not present: {DATA}")
    return load_redwood_sequence(DATA)


def test_loader(seq):
    assert len(seq) == 5 and seq.camera.fx == 525.0 and seq.camera.cx == 319.5
    d = seq.depth(0)
    assert d.dtype == np.float32 and 0.5 < np.median(d[d > 0]) < 4.0


def test_frames_agree_within_a_few_mm(seq):
    m = Mapper(seq, MapperConfig(stride=1, max_depth=4.0, voxel_size=0.005), segmenter=DepthEdgeSegmenter())
    a, b = (max(m.detections(i), key=lambda d: len(d.points)) for i in (0, 4))
    d, _ = cKDTree(b.points).query(a.points, distance_upper_bound=0.02)
    assert np.isfinite(d).mean() > 0.8
    assert np.median(d[np.isfinite(d)]) < 0.006


def test_map_command_on_real_frames(seq, tmp_path):
    build_map(DATA, tmp_path / "m.pkl.gz", progress=False, stride=1, max_depth=4.0, voxel_size=0.01,
              obj_min_detections=2)
    objs = load_map(tmp_path / "m.pkl.gz").objects
    assert len(objs) >= 3
    assert max(o["num_detections"] for o in objs) == 5       # the big surfaces are seen in every frame
    assert all(np.isfinite(o["pcd_np"]).all() and len(o["pcd_np"]) >= 30 for o in objs)
