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


def test_ids_labels_and_files_are_the_text_as_written(tmp_path):
    """YAML 1.1 reads `010` as 8 and `on` / `off` / `yes` as booleans; a manifest's ids, labels
    and files are taken as typed, so two ids never collapse into one and none goes missing."""
    import trimesh

    trimesh.creation.box(extents=[1, 1, 1]).export(tmp_path / "m.ply")
    (tmp_path / "refs.yaml").write_text("references:\n" + "".join(
        f"  - {{id: {i}, label: {lab}, file: m.ply}}\n" for i, lab in
        (("010", "box"), ("on", "no"), ("yes", "box"), ("off", "box"), ("0", "box"))))
    lib = load_library(tmp_path, n_points=500)
    assert [r.id for r in lib] == ["010", "on", "yes", "off", "0"]
    assert lib.references[1].label == "no"


def test_a_scaled_mesh_is_sampled_at_the_density_of_its_size(tmp_path):
    """The sample count comes from the model's area after `scale`: one metre box authored in
    metres, millimetres or hectometres gets the same number of points."""
    import trimesh

    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    box.export(tmp_path / "m.ply")
    box.copy().apply_scale(1000.0).export(tmp_path / "mm.ply")
    box.copy().apply_scale(0.01).export(tmp_path / "hm.ply")
    (tmp_path / "refs.yaml").write_text("references:\n  - {id: m, label: box, file: m.ply}\n"
                                        "  - {id: mm, label: box, file: mm.ply, scale: 0.001}\n"
                                        "  - {id: hm, label: box, file: hm.ply, scale: 100}\n")
    n = {r.id: len(r.points) for r in load_library(tmp_path)}
    assert abs(n["mm"] - n["m"]) <= 1 and abs(n["hm"] - n["m"]) <= 1, n      # 1: the area's last bit
    assert 50000 < n["m"] < 70000                                            # 10,000 per m2 of 6 m2


def test_a_scene_of_point_clouds_keeps_every_cloud_where_its_node_puts_it(tmp_path):
    """A .glb of two point clouds, one moved by its node: both are read, each in place."""
    import trimesh

    rng = np.random.default_rng(0)
    scene = trimesh.Scene()
    moved = np.eye(4)
    moved[:3, 3] = [2.0, 0.0, 0.0]
    scene.add_geometry(trimesh.PointCloud(rng.uniform(0, 0.5, (500, 3))), node_name="a", geom_name="a",
                       transform=moved)
    scene.add_geometry(trimesh.PointCloud(rng.uniform(0, 0.5, (700, 3))), node_name="b", geom_name="b")
    scene.export(tmp_path / "cloud.glb")
    (tmp_path / "refs.yaml").write_text("references:\n  - {id: c, label: chair, file: cloud.glb}\n")
    pts = load_library(tmp_path).references[0].points
    assert len(pts) == 1200
    assert (pts[:, 0] > 1.9).sum() == 500 and (pts[:, 0] < 0.6).sum() == 700


def test_a_model_whose_parts_are_not_all_coloured_has_no_colours(tmp_path):
    """Two meshes, one coloured red, one without colour: the model has no colours (trimesh would
    paint the second its default grey, which the colour rule would then compare)."""
    import trimesh

    red = trimesh.creation.box(extents=[1, 1, 1])
    red.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(red.vertices), 1))
    plain = trimesh.creation.box(extents=[1, 1, 1])
    plain.apply_translation([3, 0, 0])
    trimesh.Scene([red, plain]).export(tmp_path / "m.glb")
    red.export(tmp_path / "red.glb")
    (tmp_path / "refs.yaml").write_text("references:\n  - {id: c, label: chair, file: m.glb}\n"
                                        "  - {id: r, label: chair, file: red.glb}\n")
    mixed, all_red = load_library(tmp_path, n_points=4000).references
    assert mixed.colors is None
    assert all_red.colors is not None and np.allclose(all_red.colors, [1.0, 0.0, 0.0])
