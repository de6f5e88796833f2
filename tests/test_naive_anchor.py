"""bench/naive_fpfh.py, the plain FPFH pipeline the ScanNet bench runs beside the stage: its
candidates are the objects of the reference's class, and two runs place the same pose."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import open3d as o3d

from conceptgraphs_refobj.domain import Reference, SceneObject
from conceptgraphs_refobj.synth.trials import make_trial, pose_error


def _anchor():
    spec = importlib.util.spec_from_file_location("naive_fpfh", Path(__file__).parents[1] / "bench" / "naive_fpfh.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_anchor_places_its_class_and_is_deterministic():
    anchor = _anchor()
    chair, table = make_trial("chair", 0, upright=True), make_trial("table", 1, upright=True)
    objects = [SceneObject(0, "a", "table", [], table.observed, None, None),
               SceneObject(1, "b", "chair", [], chair.observed, None, None),
               SceneObject(2, "c", "floor", [], table.observed[:50], None, None, is_background=True)]
    refs = [Reference("chair_ref", "desk chair", None, chair.reference),
            Reference("lamp_ref", "lamp", None, table.reference)]
    threads = o3d.utility.get_max_threads()
    first = anchor.place(objects, refs, {"chair_ref": "chair", "lamp_ref": "lamp"})
    assert o3d.utility.get_max_threads() == threads                   # Open3D's thread limit restored
    assert anchor.place(objects, refs, {"chair_ref": "chair", "lamp_ref": "lamp"}) == first
    [p] = first["placements"]                                          # no object of the lamp's class
    assert p["ref_id"] == "chair_ref" and p["object_index"] == 1
    assert p["attempts"] == len(anchor.VOXEL_FRACTIONS) * len(anchor.SEEDS)
    rot, trans = pose_error(np.asarray(p["T_map_ref"]), chair.T_map_ref, chair.reference)
    assert rot < 5.0 and trans < 0.05, (rot, trans)
