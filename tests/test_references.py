"""Reference library: every supported format is read from real files; bad manifests say what is wrong."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import yaml

from conceptgraphs_refobj.errors import InputError
from conceptgraphs_refobj.io.references import load_library
from conceptgraphs_refobj.synth import shapes

pytestmark = pytest.mark.quick


def _manifest(root, entries):
    (root / "refs.yaml").write_text(yaml.safe_dump({"references": entries}))
    return root


@pytest.mark.parametrize("ext", [".ply", ".obj", ".stl", ".off", ".glb"])
def test_mesh_formats_are_sampled(tmp_path, ext):
    mesh = shapes.build("chair")
    mesh.export(tmp_path / f"chair{ext}")
    lib = load_library(_manifest(tmp_path, [{"id": "c", "label": "chair", "file": f"chair{ext}",
                                             "affordances": ["sit"], "description": "a chair"}]), n_points=5000)
    ref = lib.references[0]
    assert ref.points.shape == (5000, 3)
    assert np.allclose(np.sort(ref.points.max(0) - ref.points.min(0)), np.sort(mesh.extents), atol=0.02)
    assert ref.affordances == ["sit"] and ref.description == "a chair"
    if ext in (".ply", ".glb"):
        assert ref.colors is not None and ref.colors.max() <= 1.0


def test_point_cloud_files(tmp_path):
    pts = np.random.default_rng(0).uniform(size=(300, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(np.full((300, 3), 0.25))
    o3d.io.write_point_cloud(str(tmp_path / "p.pcd"), pcd)
    o3d.io.write_point_cloud(str(tmp_path / "p.ply"), pcd)
    lib = load_library(_manifest(tmp_path, [{"id": "a", "label": "x", "file": "p.pcd"},
                                            {"id": "b", "label": "x", "file": "p.ply", "scale": 2.0}]))
    a, b = lib.references
    assert np.allclose(a.points, pts) and np.allclose(a.colors, 0.25, atol=1 / 255)
    assert np.allclose(b.points, 2 * pts, atol=1e-6)


def test_sampling_is_seeded(tmp_path):
    shapes.build("table").export(tmp_path / "t.obj")
    root = _manifest(tmp_path, [{"id": "t", "label": "table", "file": "t.obj"}])
    a = load_library(root, n_points=1000, seed=3).references[0].points
    b = load_library(root, n_points=1000, seed=3).references[0].points
    c = load_library(root, n_points=1000, seed=4).references[0].points
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_bad_libraries(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_library(tmp_path / "nope")
    with pytest.raises(InputError, match="manifest is missing"):
        load_library(tmp_path)
    _manifest(tmp_path, [])
    with pytest.raises(InputError, match="library is empty"):
        load_library(tmp_path)
    _manifest(tmp_path, [{"id": "a", "label": "chair", "file": "missing.ply"}])
    with pytest.raises(InputError, match="reference file of 'a'") as err:
        load_library(tmp_path)
    assert "missing.ply" in str(err.value)
    shapes.build("chair").export(tmp_path / "c.ply")
    _manifest(tmp_path, [{"id": "a", "label": "chair", "file": "c.ply"}, {"id": "a", "label": "x", "file": "c.ply"}])
    with pytest.raises(InputError, match="duplicate reference id"):
        load_library(tmp_path)
    _manifest(tmp_path, [{"id": "a", "file": "c.ply"}])
    with pytest.raises(InputError, match="lacks a non-empty 'label'"):
        load_library(tmp_path)
    (tmp_path / "c.xyz").write_text("0 0 0\n")
    _manifest(tmp_path, [{"id": "a", "label": "x", "file": "c.xyz"}])
    with pytest.raises(InputError, match="unsupported model format"):
        load_library(tmp_path)
    (tmp_path / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")
    _manifest(tmp_path, [{"id": "a", "label": "x", "file": "broken.obj"}])
    with pytest.raises(InputError):
        load_library(tmp_path)
    (tmp_path / "refs.yaml").write_text("references: [unclosed")
    with pytest.raises(InputError, match="not valid YAML"):
        load_library(tmp_path)
