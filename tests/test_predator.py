"""PREDATOR: the network's blocks, checkpoints (official layout and ours), the registrar with the
shipped model against FPFH at low overlap, and the Hydra/CLI wiring."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conceptgraphs_refobj.geometry import transform_points  # noqa: E402
from conceptgraphs_refobj.registration.fpfh import FPFHRegistrar  # noqa: E402
from conceptgraphs_refobj.registration.predator import checkpoint  # noqa: E402
from conceptgraphs_refobj.training.pairs import PairRecipe, make_pair, scene_references  # noqa: E402
from conceptgraphs_refobj.registration.predator.model import (  # noqa: E402
    NearestUpsample, Predator, ResnetBottleneckBlock, SimpleBlock, Unary, count_parameters, preset)
from conceptgraphs_refobj.registration.predator.neighbors import (  # noqa: E402
    batch_radius_neighbors, build_pyramid, grid_subsample, to_torch_batch)
from conceptgraphs_refobj.registration.predator.registrar import SHIPPED_WEIGHTS, PredatorRegistrar  # noqa: E402
from conceptgraphs_refobj.synth.trials import make_trial, pose_error  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHAIR_B = {"arms": True, "back_h": 0.3, "seat_h": 0.48, "seat": 0.5}

pytestmark = pytest.mark.usefixtures("one_torch_thread")




@pytest.fixture(scope="module")
def pair():
    mesh = scene_references()["chair_a"]
    return make_pair(mesh, np.random.default_rng(7), PairRecipe(max_points=1500))


def _batch(p, cfg):
    return to_torch_batch(build_pyramid(p["source"], p["target"], cfg.num_layers, cfg.first_subsampling_dl,
                                        cfg.conv_radius, cfg.neighbor_limits))


# ----------------------------------------------------------------------------- neighbours
def test_grid_subsample_and_radius_neighbours_are_exact():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (1500, 3))
    sub = grid_subsample(pts, 0.1)
    cells = np.unique(np.floor((pts - pts.min(0)) / 0.1).astype(int), axis=0)
    assert len(sub) == len(cells)
    nb = batch_radius_neighbors(pts, pts, [500, 1000], [500, 1000], 0.1, 200)
    # brute force: every neighbour within the radius, in the same cloud, nearest first, padded with 1500
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    for i in (0, 5, 499, 500, 1499):
        lo, hi = (0, 500) if i < 500 else (500, 1500)
        true = set(np.flatnonzero(d[i, lo:hi] <= 0.1) + lo)
        got = nb[i][nb[i] < 1500]
        assert set(got) == true
        assert np.all(np.diff(d[i, got]) >= -1e-12) and got[0] == i
        assert np.all(nb[i][len(got):] == 1500)


# ----------------------------------------------------------------------------- network
def test_presets_match_the_official_sizes():
    indoor = Predator(preset("indoor"))
    assert count_parameters(indoor) == 7_424_900 and len(indoor.state_dict()) == 74
    assert count_parameters(Predator(preset("small"))) < 1_000_000
    cfg = preset("indoor")
    assert (cfg.first_subsampling_dl, cfg.num_layers, cfg.first_feats_dim, cfg.final_feats_dim, cfg.gnn_feats_dim,
            cfg.conv_radius, cfg.num_kernel_points, cfg.KP_extent, cfg.dgcnn_k, cfg.num_head) == \
        (0.025, 4, 128, 32, 256, 2.5, 15, 2.0, 10, 4)


def test_every_block_keeps_the_declared_shapes(pair):
    torch.manual_seed(0)
    cfg = preset("small")
    model = Predator(cfg)
    batch = _batch(pair, cfg)
    n_level = [len(p) for p in batch["points"]]
    seen = []

    def hook(module, args, out):
        seen.append((module, out.shape))

    for m in list(model.encoder) + list(model.decoder):
        m.register_forward_hook(hook)
    with torch.no_grad():
        feats, overlap, match = model(batch)
    assert len(seen) == len(model.encoder) + len(model.decoder)
    for module, shape in seen[:len(model.encoder)]:
        level = module.layer + (1 if module.strided else 0)
        width = module.conv.weights.shape[2] if isinstance(module, SimpleBlock) else module.unary2.linear.out_features
        assert isinstance(module, (SimpleBlock, ResnetBottleneckBlock))
        assert tuple(shape) == (n_level[level], width)
    for module, shape in seen[len(model.encoder):]:
        if isinstance(module, NearestUpsample):
            assert shape[0] == n_level[module.layer - 1]
        else:
            assert isinstance(module, Unary) and shape[1] == module.linear.out_features
    n = n_level[0]
    assert feats.shape == (n, cfg.final_feats_dim) and overlap.shape == (n,) and match.shape == (n,)
    assert torch.allclose(feats.norm(dim=1), torch.ones(n), atol=1e-4)
    assert float(overlap.min()) >= 0 and float(overlap.max()) <= 1
    assert float(match.min()) >= 0 and float(match.max()) <= 1
    assert float(overlap.std()) > 0  # not a constant head


def test_same_seed_same_network_and_output(pair):
    cfg = preset("small")
    outs = []
    for _ in range(2):
        torch.manual_seed(3)
        model = Predator(cfg).eval()
        with torch.no_grad():
            outs.append(model(_batch(pair, cfg)))
    for a, b in zip(*outs):
        assert torch.equal(a, b)
    torch.manual_seed(4)
    with torch.no_grad():
        other = Predator(cfg).eval()(_batch(pair, cfg))
    assert not torch.equal(other[0], outs[0][0])


# ----------------------------------------------------------------------------- checkpoints
def _official_state(model) -> dict:
    gen = torch.Generator().manual_seed(0)
    return {checkpoint.ours_to_official(k): torch.randn(v.shape, generator=gen) for k, v in model.state_dict().items()}


def test_official_layout_loads_and_corruption_is_named(tmp_path):
    model = Predator(preset("indoor"))
    official = _official_state(model)
    assert len(official) == 74
    assert {"epsilon", "bottle.weight", "gnn.layers.1.attn.proj.2.bias", "proj_gnn.weight", "proj_score.bias",
            "encoder_blocks.0.KPConv.kernel_points", "encoder_blocks.1.unary_shortcut.mlp.weight",
            "decoder_blocks.5.mlp.weight"} <= set(official)
    path = tmp_path / "model_best_loss.pth"
    torch.save({"state_dict": official, "epoch": 3}, path)
    loaded, cfg = checkpoint.load_model(path, preset="indoor")
    assert cfg.gnn_feats_dim == 256
    assert torch.equal(loaded.temperature_logit, official["epsilon"])
    assert torch.equal(loaded.encoder[0].conv.kernel_points, official["encoder_blocks.0.KPConv.kernel_points"])
    assert torch.equal(loaded.attention.layers[1].attn.proj[2].bias, official["gnn.layers.1.attn.proj.2.bias"])

    bad = dict(official, **{"decoder_blocks.5.mlp.weight": torch.zeros(34, 191)})
    with pytest.raises(checkpoint.CheckpointError, match=r"decoder_blocks\.5\.mlp\.weight.*shape") as e:
        checkpoint.official_to_ours(bad, model.state_dict(), path)
    assert path.name in str(e.value)
    bad = dict(official, **{"encoder_blocks.2.deformable_offsets": torch.zeros(3)})
    with pytest.raises(checkpoint.CheckpointError, match=r"unknown key 'encoder_blocks\.2\.deformable_offsets'"):
        checkpoint.official_to_ours(bad, model.state_dict(), path)
    bad = {k: v for k, v in official.items() if k != "gnn.layers.0.conv2.weight"}
    torch.save({"state_dict": bad}, tmp_path / "missing.pth")
    with pytest.raises(checkpoint.CheckpointError, match=r"missing key 'gnn\.layers\.0\.conv2\.weight'.*") as e:
        checkpoint.load_model(tmp_path / "missing.pth", preset="indoor")
    assert "missing.pth" in str(e.value)
    # the official indoor weights do not fit the small network
    with pytest.raises(checkpoint.CheckpointError, match="shape"):
        checkpoint.load_model(path, preset="small")


def test_our_format_roundtrips_and_missing_weights_are_named(tmp_path):
    torch.manual_seed(1)
    model = Predator(preset("small"))
    path = checkpoint.save(tmp_path / "ours.pt", model, {"note": "test"})
    loaded, cfg = checkpoint.load_model(path)
    assert cfg == model.cfg
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    with pytest.raises(checkpoint.CheckpointError, match="nowhere.pt"):
        PredatorRegistrar(weights=str(tmp_path / "nowhere.pt"))


def test_torch_is_not_imported_by_the_rest_of_the_package():
    code = ("import sys; import conceptgraphs_refobj.config, conceptgraphs_refobj.strategy, "
            "conceptgraphs_refobj.stage, conceptgraphs_refobj.registration.fpfh, "
            "conceptgraphs_refobj.registration.predator.registrar, conceptgraphs_refobj.registration.predator.checkpoint; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr


# ----------------------------------------------------------------------------- the shipped model
#: (kind, variant, keep fraction, seed): the default scene's chair_a, chair_b, table and sofa at 10, 20, 30 %
MODELS = [("chair", None), ("chair", CHAIR_B), ("table", None), ("sofa", None)]
LOW_OVERLAP = [(*MODELS[i % 4], (0.1, 0.2, 0.3)[i // 4], i) for i in range(12)]


@pytest.fixture(scope="module")
def low_overlap_results():
    pred, fpfh = PredatorRegistrar(voxel_size=0.025), FPFHRegistrar(voxel_size=0.04)
    out = {"predator": [], "fpfh": []}
    for kind, variant, keep, seed in LOW_OVERLAP:
        trial = make_trial(kind, 500 + seed, keep_fraction=keep, noise=0.005, variant=variant)
        for name, reg in (("predator", pred), ("fpfh", fpfh)):
            res = reg.register(trial.reference, trial.observed, seed=seed)
            rot, trans = pose_error(res.transformation, trial.T_map_ref, trial.reference)
            out[name].append(rot < 5 and trans < 0.05)
    return out


def test_shipped_model_is_packaged():
    assert SHIPPED_WEIGHTS.is_file() and SHIPPED_WEIGHTS.stat().st_size < 8_000_000
    model, cfg = checkpoint.load_model(SHIPPED_WEIGHTS)
    assert cfg.num_layers == 3 and count_parameters(model) < 1_000_000


def test_shipped_model_matches_better_than_chance_at_low_overlap():
    """Held-out views (10-30 % of the surface) of the references the model was trained for.

    The shipped model is weak (45 CPU minutes of training, docs/PREDATOR.md): RANSAC turns its
    matches into a pose within 5 deg / 5 cm for at most one of these 12 views (FPFH: 3 of 12,
    `bench/predator_vs_fpfh.py`). What it must do is match better than chance: the share of
    its feature matches that the true pose confirms (within the RANSAC distance; 1.4 % at the
    time of writing) is well above the share for the same points paired at random (0 %)."""
    pred = PredatorRegistrar(voxel_size=0.025)
    rng = np.random.default_rng(0)
    true_share, chance_share = [], []
    for kind, variant, keep, seed in LOW_OVERLAP:
        trial = make_trial(kind, 500 + seed, keep_fraction=keep, noise=0.005, variant=variant)
        entry, key = pred._reference_entry(trial.reference)
        ref, obs = entry[key], pred._prepare(trial.observed, seed)
        corr = pred.correspondences(*pred.infer(ref, obs), seed)
        dist = pred.ransac_distance_factor * pred.voxel_size
        T_ref_map = np.linalg.inv(trial.T_map_ref)
        moved = transform_points(T_ref_map, obs["metric"][corr[:, 0]])
        true_share.append(np.mean(np.linalg.norm(moved - ref["metric"][corr[:, 1]], axis=1) < dist))
        shuffled = ref["metric"][rng.permutation(corr[:, 1])]
        chance_share.append(np.mean(np.linalg.norm(moved - shuffled, axis=1) < dist))
    print(f"confirmed matches: {np.mean(true_share):.1%} (random pairing {np.mean(chance_share):.1%})")
    assert np.mean(true_share) > 2 * np.mean(chance_share) + 0.005


@pytest.mark.xfail(strict=True, reason="the shipped small model does not beat FPFH at low overlap yet "
                                       "(0/12 vs 3/12); a better model turns this into a failure to notice")
def test_shipped_model_beats_fpfh_at_low_overlap(low_overlap_results):
    assert np.mean(low_overlap_results["predator"]) > np.mean(low_overlap_results["fpfh"])


def test_registrar_is_deterministic_under_a_seed():
    trial = make_trial("chair", 77, keep_fraction=0.5)
    reg = PredatorRegistrar(voxel_size=0.025)
    a = reg.register(trial.reference, trial.observed, seed=5)
    b = PredatorRegistrar(voxel_size=0.025).register(trial.reference, trial.observed, seed=5)
    assert np.array_equal(a.transformation, b.transformation) and a.converged
    few = reg.register(trial.reference, trial.observed[:10], seed=0)
    assert not few.converged and "fewer than" in few.info["reason"]


# ----------------------------------------------------------------------------- Hydra and the CLI
def test_registrar_predator_composes_through_hydra():
    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj.config import build_registrars

    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        cfg = compose(config_name="refine_app", overrides=["registrar=predator", "map=a", "refs=b", "out=c"])
    regs = build_registrars(cfg)
    assert [type(r).__name__ for r in regs] == ["PredatorRegistrar"] * 2
    assert [r.voxel_size for r in regs] == [0.025, 0.08]
    assert regs[0].weights == SHIPPED_WEIGHTS


def test_an_empty_weights_path_is_refused_and_our_files_keep_our_recipe():
    """`registrar.weights=` (an unset shell variable) silently loaded the shipped model; it is
    a configuration error now. A file in our format keeps our recipe when a preset is given
    (the preset names an official checkpoint's architecture; ours carries its own)."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.errors import ConfigError
    from support import compose_app

    with pytest.raises(ConfigError, match="registrar.weights is empty"):
        build_stage(compose_app(["registrar=predator", "registrar.weights=", "progress=false"]))
    ours = PredatorRegistrar(preset="indoor")                       # the shipped file, our format
    assert ours.weights == SHIPPED_WEIGHTS and ours.recipe == "ours"
    assert PredatorRegistrar(preset="indoor", recipe="official").recipe == "official"   # asked for


def test_refine_job_runs_with_predator(example_copy, table_refs, tmp_path, capsys):
    """The refine job with `registrar=predator` (in-process: the app's composition and run, not
    the process boundary, are what is tested here)."""
    from conceptgraphs_refobj.io.mapfile import load_map
    from conceptgraphs_refobj.refine import run
    from support import compose_app

    out = tmp_path / "refined.pkl.gz"
    record = run(compose_app([f"map={example_copy / 'map.pkl.gz'}", f"refs={table_refs}", f"out={out}",
                              "registrar=predator", "progress=false", "registrar.voxel_size=0.025",
                              "strategy.retries=1"]))
    printed = capsys.readouterr().out
    assert "Reference refinement" in printed and "predator" in printed and out.exists()
    attempts = [p["registrar"] for p in record["placements"] + record["rejected"]]
    assert attempts and set(attempts) == {"predator"}
    assert load_map(out).data["refobj"] == record


def test_registrar_runs_on_an_official_layout_checkpoint(tmp_path):
    """An official-layout checkpoint drives the registrar exactly as the network it was saved
    from: a key mapped wrongly or left out changes the features, hence the matches and the pose."""
    torch.manual_seed(2)
    model = Predator(preset("indoor"))
    path = tmp_path / "official.pth"
    torch.save({"state_dict": {checkpoint.ours_to_official(k): v for k, v in model.state_dict().items()}}, path)
    trial = make_trial("chair", 3, keep_fraction=0.6)
    from_file = PredatorRegistrar(voxel_size=0.025, weights=str(path), preset="indoor", max_points=800)
    in_memory = PredatorRegistrar(voxel_size=0.025, network=model, recipe="official", max_points=800)
    a = from_file.register(trial.reference, trial.observed, seed=0)
    b = in_memory.register(trial.reference, trial.observed, seed=0)
    assert a.registrar == "predator" and a.info["correspondences"] >= 3
    assert a.info["correspondences"] == b.info["correspondences"]
    assert np.array_equal(a.transformation, b.transformation)
    _, cfg = from_file.model()
    assert cfg.first_feats_dim == 128
    # a checkpoint that differs in one tensor gives other features: the comparison can fail
    state = {checkpoint.ours_to_official(k): v.clone() for k, v in model.state_dict().items()}
    key = next(k for k in state if k.endswith("proj_gnn.weight"))
    state[key] = state[key] + 0.5 * torch.randn_like(state[key])
    torch.save({"state_dict": state}, tmp_path / "other.pth")
    other = PredatorRegistrar(voxel_size=0.025, weights=str(tmp_path / "other.pth"), preset="indoor", max_points=800)
    entry, pkey = other._reference_entry(trial.reference)
    feats_other = other.infer(entry[pkey], other._prepare(trial.observed, 0))[0]
    entry, pkey = in_memory._reference_entry(trial.reference)
    feats_model = in_memory.infer(entry[pkey], in_memory._prepare(trial.observed, 0))[0]
    assert not np.allclose(feats_other, feats_model, atol=1e-4)


def test_training_reads_a_reference_library_and_makes_overlapping_pairs(example_dir):
    from conceptgraphs_refobj.geometry import transform_points
    from conceptgraphs_refobj.training.pairs import load_reference_meshes
    from scipy.spatial import cKDTree

    meshes = load_reference_meshes(example_dir / "refs")
    assert meshes and all(len(m.faces) for m in meshes.values())
    rng = np.random.default_rng(0)
    for mesh in meshes.values():
        p = make_pair(mesh, rng, PairRecipe(max_points=100_000, p_partial_source=0.0, noise=(0.0, 0.002)))
        d, _ = cKDTree(transform_points(p["T"], p["source"])).query(p["target"])
        # the target is a view of the complete source: nearly all of it lies on the moved source
        assert np.mean(d < 0.0375) > 0.9, np.mean(d < 0.0375)
        wrong, _ = cKDTree(p["source"]).query(p["target"])  # without the true transform: no overlap
        assert np.mean(wrong < 0.0375) < 0.5


def test_training_meshes_stand_on_their_declared_up_axis(tmp_path):
    """A model declared `up: [0, 1, 0]` (and a .glb, +y by convention) is turned so that its up
    is +z, the axis `rotation=yaw` pairs spin about; it was spun about its own horizontal z. The
    ids are read as the library reads them (`010` stays `010`)."""
    import trimesh

    from conceptgraphs_refobj.training.pairs import load_reference_meshes

    tall = trimesh.creation.box(extents=(0.2, 1.5, 0.3))              # long along y, its up
    tall.export(tmp_path / "lamp.ply")
    tall.export(tmp_path / "lamp.glb")
    (tmp_path / "refs.yaml").write_text("references:\n  - {id: 010, label: lamp, file: lamp.ply, up: [0, 1, 0]}\n"
                                        "  - {id: g, label: lamp, file: lamp.glb}\n"
                                        "  - {id: z, label: lamp, file: lamp.ply}\n")
    meshes = load_reference_meshes(tmp_path)
    assert sorted(meshes) == ["010", "g", "z"]
    for key in ("010", "g"):
        assert np.argmax(meshes[key].extents) == 2, (key, meshes[key].extents)
    assert np.argmax(meshes["z"].extents) == 1                        # no up declared: as it is


def test_combined_is_never_worse_than_fpfh_alone_at_high_overlap():
    """FPFH and PREDATOR attempts under the default rules vs FPFH alone, held-out high-overlap
    views, one attempt per registrar and voxel. The combined run makes every attempt (no early
    stop), so PREDATOR's hypotheses are always among the candidates: the test fails if one of
    them ever displaces a right FPFH pose."""
    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj.config import build_registrars, build_scorer, build_strategy, build_verifier

    every = ["strategy.consensus_stop=false", "strategy.stop_quality=null", "strategy.screen=false"]
    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        cfgs = {name: compose(config_name="refine_app", overrides=[f"registrar={name}", "map=a", "refs=b", "out=c",
                                                                    "strategy.retries=1",
                                                                    *(every if name == "combined" else [])])
                for name in ("fpfh", "combined")}
    ok, predator_attempts = {}, []
    for name, cfg in cfgs.items():
        regs, strat, scorer = build_registrars(cfg), build_strategy(cfg), build_scorer(cfg)
        verifier = build_verifier(cfg)
        ok[name] = []
        for k, kind in enumerate(("chair", "table", "sofa", "desk")):
            trial = make_trial(kind, 900 + k, keep_fraction=0.7, noise=0.005)
            out = strat.run(regs, trial.reference, trial.observed,
                            verifier.judge(scorer, trial.reference, trial.observed), 0, (0, k))
            rot, trans = pose_error(out.chosen.result.transformation, trial.T_map_ref, trial.reference)
            ok[name].append(out.accepted and rot < 5 and trans < 0.05)
            if name == "combined":
                predator_attempts.append(sum(a.result.registrar == "predator" for a in out.attempts))
    assert all(n >= 2 for n in predator_attempts), predator_attempts
    assert sum(ok["fpfh"]) >= 3, ok
    assert all(c or not f for c, f in zip(ok["combined"], ok["fpfh"])), ok


def test_the_features_command_does_not_write_over_its_inputs(tmp_path):
    """`out=src.npy` replaced the source cloud with the features archive."""
    from conceptgraphs_refobj.registration.predator import features

    src, tgt = tmp_path / "src.npy", tmp_path / "tgt.npy"
    np.save(src, np.random.default_rng(0).uniform(0, 1, (300, 3)))
    np.save(tgt, np.random.default_rng(1).uniform(0, 1, (300, 3)))
    before = src.read_bytes()
    code = features.main([f"weights={SHIPPED_WEIGHTS}", f"source={src}", f"target={tgt}", f"out={src}"])
    assert code == 2 and src.read_bytes() == before
