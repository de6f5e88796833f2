"""PREDATOR parity with the official implementation (prs-eth/OverlapPredator, commit 8c78f12).

Reference data: shared/data/predator_parity/ beside the repository (shared/data/README.md): a
randomly initialised official indoor checkpoint, the official demo's two 3DMatch fragments
(already voxelised at 2.5 cm), the official collate's pyramid and the network's outputs.

Targets (docs/PREDATOR.md): >= 95 % of the points with feature cosine >= 0.999 to the official
features, overlap and saliency within 0.01 for >= 95 % of the points, and the pyramid sizes
per level equal to the official ones.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conceptgraphs_refobj.registration.predator import features as features_cli  # noqa: E402
from conceptgraphs_refobj.registration.predator.checkpoint import load_model  # noqa: E402
from conceptgraphs_refobj.registration.predator.neighbors import (  # noqa: E402
    build_pyramid, grid_subsample)
from conceptgraphs_refobj.registration.predator.registrar import (  # noqa: E402
    OFFICIAL_RECIPE, OURS_RECIPE, RECIPE_KEYS, PredatorRegistrar)

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "predator_parity"
FILES = ("official_random_indoor.pth", "src_cloud_bin_21.npy", "tgt_cloud_bin_34.npy", "official_outputs.npz")

pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.skipif(not all((DATA / f).is_file() for f in FILES),
                                reason=f"PREDATOR parity data not found ({DATA}: needs {', '.join(FILES)})")]

WEIGHTS, SRC, TGT = DATA / FILES[0], DATA / FILES[1], DATA / FILES[2]




@pytest.fixture(scope="module")
def official():
    return dict(np.load(DATA / "official_outputs.npz"))


@pytest.fixture(scope="module")
def clouds():
    return np.load(SRC), np.load(TGT)


@pytest.fixture(scope="module")
def network():
    return load_model(WEIGHTS, "indoor")


def _levels(o: dict) -> int:
    return int(o["limits"].shape[0])


def _scores(feats, overlap, saliency, o) -> dict:
    cos = np.sum(feats * o["feats"], axis=1)
    return {"cos_share": float(np.mean(cos >= 0.999)), "cos_median": float(np.median(cos)),
            "overlap_share": float(np.mean(np.abs(overlap - o["overlap"]) <= 0.01)),
            "saliency_share": float(np.mean(np.abs(saliency - o["saliency"]) <= 0.01))}


def _assert_targets(s: dict) -> None:
    assert s["cos_share"] >= 0.95 and s["overlap_share"] >= 0.95 and s["saliency_share"] >= 0.95, s


# ----------------------------------------------------------------------------- the network alone
def test_official_pyramid_gives_the_official_outputs(network, official):
    """The network on the official pyramid: differences are float rounding only (~1e-6)."""
    model, _ = network
    o, L = official, _levels(official)
    batch = {k: [torch.as_tensor(o[f"{k}_{l}"]).long() for l in range(L)] for k in ("neighbors", "pools", "upsamples")}
    batch["points"] = [torch.as_tensor(o[f"points_{l}"]).float() for l in range(L)]
    batch["lengths"] = [torch.as_tensor(o[f"lengths_{l}"]).long() for l in range(L)]
    batch["features"] = torch.as_tensor(o["features_in"]).float()
    with torch.no_grad():
        feats, overlap, saliency = (t.numpy() for t in model(batch))
    assert np.abs(feats - o["feats"]).max() < 1e-4
    assert np.abs(overlap - o["overlap"]).max() < 1e-4 and np.abs(saliency - o["saliency"]).max() < 1e-4


# ----------------------------------------------------------------------------- our preprocessing
def test_official_style_pyramid_matches_level_by_level(clouds, official, network):
    src, tgt = clouds
    o, L = official, _levels(official)
    _, cfg = network          # indoor: 0.025 m first voxel, conv radius 2.5, L levels
    a, b = (features_cli.prepare_cloud(c, cfg, "official", subsample=False) for c in (src, tgt))
    assert features_cli.pair_limits(a, b) == o["limits"].tolist()       # the registrar's calibration
    pyr = build_pyramid(src, tgt, L, 0.025, 2.5, o["limits"].tolist(), "official")
    for level in range(L):
        assert pyr["lengths"][level].tolist() == o[f"lengths_{level}"].tolist(), level
        for key in ("neighbors", "pools", "upsamples"):
            assert pyr[key][level].shape[1] == o[f"{key}_{level}"].shape[1], (key, level)
    # levels 0 and 1: the very same points (float32), in the input / any order
    assert np.array_equal(pyr["points"][0], o["points_0"])
    for level in (1,):
        assert np.array_equal(np.unique(pyr["points"][level], axis=0), np.unique(o[f"points_{level}"], axis=0))
    # level 0: the same neighbour sets except where ties at the limit are cut differently
    ours, theirs = pyr["neighbors"][0], o["neighbors_0"]
    differ = np.mean([set(a) != set(b) for a, b in zip(ours.tolist(), theirs.tolist())])
    assert differ < 0.03, differ


def test_grid_anchor_is_floor_of_min():
    """Official cells start at floor(min / dl) * dl, not at the cloud's minimum."""
    pts = np.array([[0.06, 0.0, 0.0], [0.09, 0.0, 0.0], [0.11, 0.0, 0.0]])
    assert len(grid_subsample(pts, 0.1, "official")) == 2      # cells [0, 0.1) and [0.1, 0.2)
    assert len(grid_subsample(pts, 0.1, "ours")) == 1          # one cell [0.06, 0.16)


# ----------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def cli_output(tmp_path_factory):
    out = tmp_path_factory.mktemp("parity") / "feats.npz"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "conceptgraphs_refobj.registration.predator.features", f"weights={WEIGHTS}",
           "preset=indoor", f"source={SRC}", f"target={TGT}", f"out={out}", "subsample=false", "threads=1"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return dict(np.load(out)), p.stdout


def test_features_command_reaches_the_parity_targets(cli_output, official):
    out, stdout = cli_output
    o, L = official, _levels(official)
    assert out["feats"].shape == o["feats"].shape and out["overlap"].shape == o["overlap"].shape
    assert out["lengths"].tolist() == [o[f"lengths_{l}"].tolist() for l in range(L)]
    assert out["limits"].tolist() == o["limits"].tolist()      # calibrated on the pair
    s = _scores(out["feats"], out["overlap"], out["saliency"], o)
    print(f"parity: {s}")
    _assert_targets(s)
    assert "L0 25337+14602" in stdout


def test_official_recipe_registrar_sees_what_the_official_demo_sees(network, clouds, official):
    """`registrar=predator weights=... preset=indoor` (recipe auto -> official) at 2.5 cm: the
    already voxelised fragments are fed as they are, limits calibrated on the pair."""
    src, tgt = clouds
    reg = PredatorRegistrar(voxel_size=0.025, weights=str(WEIGHTS), preset="indoor")
    reg._shared["model"], reg._shared["cfg"] = network
    assert reg.recipe == "official" and reg.style == "official"
    assert (reg.max_points, reg.mutual, reg.subsample, reg.n_points) == (30000, False, "auto", 1000)
    a, b = reg._prepare(src, seed=0), reg._prepare(tgt, seed=0)
    assert len(a["metric"]) == len(src) and len(b["metric"]) == len(tgt)
    fa, sa, fb, sb = reg.infer(a, b)
    cos = np.sum(np.concatenate([fa, fb]) * official["feats"], axis=1)
    assert np.mean(cos >= 0.999) >= 0.95
    score = official["overlap"] * official["saliency"]
    assert np.mean(np.abs(np.concatenate([sa, sb]) - score) <= 0.01) >= 0.95


def test_recipes_resolve_from_the_presets():
    rec = OFFICIAL_RECIPE
    assert set(rec) == set(RECIPE_KEYS)
    assert (rec["max_points"], rec["mutual"], rec["n_points"], rec["ransac_max_iteration"],
            rec["ransac_confidence"], rec["ransac_distance_factor"] * 0.025) == (30000, False, 1000, 50000, 0.999, 0.05)
    shipped = PredatorRegistrar(voxel_size=0.025)
    assert shipped.recipe == "ours"
    assert {k: getattr(shipped, k) for k in RECIPE_KEYS} == {**OURS_RECIPE, "neighbor_limits": None}
    given = PredatorRegistrar(voxel_size=0.025, weights=str(WEIGHTS), preset="indoor", max_points=800,
                              neighbor_limits=[41, 38, 36, 35])
    assert given.recipe == "official" and given.max_points == 800 and given.neighbor_limits == (41, 38, 36, 35)
    assert PredatorRegistrar(voxel_size=0.025, weights=str(WEIGHTS), preset="indoor", recipe="ours").max_points == 3000


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("case", ["missing", "shape", "nan", "unknown_key", "bad_value"])
def test_features_command_refuses_bad_input(case, tmp_path, capsys):
    args = {"weights": str(WEIGHTS), "preset": "indoor", "source": str(SRC), "target": str(TGT),
            "out": str(tmp_path / "o.npz")}
    named = None
    if case == "missing":
        args["source"] = named = str(tmp_path / "nowhere.npy")
    elif case in ("shape", "nan"):
        pts = np.load(SRC)[:100]
        if case == "nan":
            pts[7, 2] = np.nan
        else:
            pts = pts[:, :2]
        named = str(tmp_path / f"{case}.npy")
        np.save(named, pts)
        args["target"] = named
    argv = [f"{k}={v}" for k, v in args.items()]
    if case == "unknown_key":
        argv.append("voxel=0.05")
        named = "voxel"
    if case == "bad_value":
        argv.append("subsample=maybe")
        named = "subsample"
    assert features_cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert named in err[0] and err[0].startswith("features: error:"), err      # one line, or one plus the usage
    assert len(err) == 1 or (len(err) == 2 and err[1].startswith("usage:")), err
    assert not (tmp_path / "o.npz").exists()
