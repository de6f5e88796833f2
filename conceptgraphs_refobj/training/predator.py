"""Train or fine-tune PREDATOR on a reference library and the built-in furniture shapes.

    python -m conceptgraphs_refobj.training.predator out=DIR [refs=LIB_DIR] [scene=room0_like]
        [preset=small] [iterations=3000] [minutes=45] [seed=0] [init=CKPT] [val_every=500] [threads=1]
    python -m conceptgraphs_refobj.training.predator overfit=true [iterations=300] [log_every=20]
        [overfit_points=600] [seed=0] [out=DIR]

`overfit=true` trains on ONE fixed pair and logs the losses and the feature-match recall
(`feature_match_recall`) every `log_every` iterations: the check that the losses, the
correspondences and the data pipeline can learn at all (`overfit`).

Every pair is drawn from a generator seeded by (seed, iteration), so a run that
is resumed (DIR/last.pt exists) continues the same stream. Writes DIR/last.pt
(resumable: network, optimiser, iteration), DIR/best.pt (best validation
recall, our weights format) and DIR/log.jsonl.

Losses (Huang et al. 2021, Sec. 3.5): circle loss on the features of ground-truth
correspondences, class-balanced BCE on the overlap score and on the matchability
score (does the point's feature nearest neighbour land within
`matchability_radius` of its true position).
Validation: registration recall (rotation < 5 deg and centroid translation
< 5 cm) of the full registrar on held-out views of the scene references; with
`val_real=PAIRS.npz` (`python -m conceptgraphs_refobj.training.pairs rooms=held_out`),
on those real cross-scan pairs of the held-out rooms instead, posed as the real-pairs
benchmark poses them, at its bar (10 deg / 10 cm).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import transform_points


@dataclass
class TrainConfig:
    out: str = ""
    refs: str = ""                 # optional reference library folder (refs.yaml)
    scene: str = "room0_like"      # its chair/table/sofa models join the training set ("" = none)
    scene_seed: int = 0
    preset: str = "small"
    init: str = ""                 # start from these weights (fine-tuning)
    iterations: int = 3000
    minutes: float = 45.0          # wall-clock budget; stops (and saves) when spent
    seed: int = 0
    lr: float = 1e-3
    lr_decay: float = 0.5          # multiplied in every `lr_step` iterations
    lr_step: int = 1000
    weight_decay: float = 1e-6
    p_generic: float = 0.4         # share of pairs from the generic shapes
    real_pairs: str = ""           # real cross-scan object pairs (`python -m conceptgraphs_refobj.training.pairs`)
    p_real: float = 0.0            # share of iterations on a real pair (when real_pairs is given)
    rotation: str = "any"          # poses of the pairs: any rotation, or yaw (upright, `tilt_deg` of tilt noise)
    tilt_deg: float = 3.0
    val_real: str = ""             # held-out real pairs (`training.pairs rooms=held_out`): validate on them
    val_every: int = 500
    val_pairs: int = 24
    save_every: int = 100
    threads: int = 1
    # loss (the official indoor values)
    pos_radius: float = 0.0375
    safe_radius: float = 0.1
    overlap_radius: float = 0.0375
    matchability_radius: float = 0.05
    pos_margin: float = 0.1
    neg_margin: float = 1.4
    log_scale: float = 24.0
    max_points: int = 256
    w_circle: float = 1.0
    w_overlap: float = 1.0
    w_match: float = 1.0
    pair_points: int = 3000        # cap per cloud of the training pairs (PairRecipe.max_points)
    fmr_radius: float = 0.05       # feature-match recall: a match is correct within this (2 voxels)
    log_every: int = 50            # log losses and running recall every this many iterations
    # single-pair overfit (`overfit`)
    overfit: bool = False
    overfit_points: int = 600      # cap per cloud of the overfit pair


# ----------------------------------------------------------------------------- losses
def weighted_bce(pred, gt):
    """Class-balanced BCE: each class weighted by the other's share (the official rule)."""
    import torch.nn.functional as F

    w_neg = gt.mean()
    weights = gt * (1 - w_neg) + (1 - gt) * w_neg
    return (weights * F.binary_cross_entropy(pred.clamp(1e-6, 1 - 1e-6), gt, reduction="none")).mean()


def circle_loss(coords_dist, feats_dist, cfg: TrainConfig, pos_optimal: float = 0.1, neg_optimal: float = 1.4):
    import torch
    import torch.nn.functional as F

    pos = coords_dist < cfg.pos_radius
    neg = coords_dist > cfg.safe_radius
    row = (pos.sum(-1) > 0) & (neg.sum(-1) > 0)
    col = (pos.sum(-2) > 0) & (neg.sum(-2) > 0)
    pos_w = torch.clamp(feats_dist - 1e5 * (~pos).float() - pos_optimal, min=0).detach()
    neg_w = torch.clamp(neg_optimal - (feats_dist + 1e5 * (~neg).float()), min=0).detach()
    lp = cfg.log_scale * (feats_dist - cfg.pos_margin) * pos_w
    ln = cfg.log_scale * (cfg.neg_margin - feats_dist) * neg_w
    loss_row = F.softplus(torch.logsumexp(lp, -1) + torch.logsumexp(ln, -1)) / cfg.log_scale
    loss_col = F.softplus(torch.logsumexp(lp, -2) + torch.logsumexp(ln, -2)) / cfg.log_scale
    if not row.any() or not col.any():
        return None
    return (loss_row[row].mean() + loss_col[col].mean()) / 2


def feature_match_recall(feats_src, feats_tgt, source, target, T, overlap_radius: float = 0.0375,
                         radius: float = 0.05) -> float:
    """Feature-match recall of one pair (the trainer's and the overfit check's definition).

    The ground-truth overlapping source points are those with a target point within
    `overlap_radius` of T @ s (T = T_target_source). For each of them, take its nearest
    neighbour in feature space (Euclidean, on the unit features) among ALL target points;
    it is correct when that target point lies within `radius` (default 5 cm = 2 voxels of
    the shipped 2.5 cm model) of T @ s, the true corresponding location. Returns the
    fraction correct (0.0 when nothing overlaps)."""
    fs = np.asarray(feats_src.detach().cpu().numpy() if hasattr(feats_src, "detach") else feats_src, np.float64)
    ft = np.asarray(feats_tgt.detach().cpu().numpy() if hasattr(feats_tgt, "detach") else feats_tgt, np.float64)
    src_w = transform_points(T, np.asarray(source, np.float64))
    target = np.asarray(target, np.float64)
    d, _ = cKDTree(target).query(src_w, distance_upper_bound=overlap_radius)
    over = np.isfinite(d)
    if not over.any():
        return 0.0
    _, nn = cKDTree(ft).query(fs[over])
    return float((np.linalg.norm(target[nn] - src_w[over], axis=1) < radius).mean())


def pair_losses(feats, overlap, match, source, target, T, cfg: TrainConfig, rng) -> dict | None:
    """Losses of one stacked pair (source first); None when the clouds do not overlap."""
    import torch

    n = len(source)
    src_w = transform_points(T, source)
    pairs = cKDTree(src_w).sparse_distance_matrix(cKDTree(target), cfg.overlap_radius, output_type="ndarray")
    if len(pairs) < 8:
        return None
    si, ti = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    gt_over = np.zeros(len(source) + len(target), dtype=np.float32)
    gt_over[si] = 1.0
    gt_over[n + ti] = 1.0
    out = {"overlap": weighted_bce(overlap, torch.from_numpy(gt_over))}

    # matchability: does the feature NN among the other cloud's overlapping points land near the truth
    us, ut = np.unique(si), np.unique(ti)
    with torch.no_grad():
        fs, ft = feats[:n][us], feats[n:][ut]
        sim = fs @ ft.t()
        nn_t = sim.argmax(1).numpy()
        nn_s = sim.argmax(0).numpy()
    d1 = np.linalg.norm(src_w[us] - target[ut][nn_t], axis=1)
    d2 = np.linalg.norm(target[ut] - src_w[us][nn_s], axis=1)
    gt_match = torch.from_numpy(np.concatenate([d1, d2]) < cfg.matchability_radius).float()
    out["match"] = weighted_bce(torch.cat([match[:n][us], match[n:][ut]]), gt_match)

    # circle loss on at most max_points true correspondences
    close = pairs["v"] < cfg.pos_radius - 0.001
    si, ti = si[close], ti[close]
    if len(si) > cfg.max_points:
        pick = rng.choice(len(si), cfg.max_points, replace=False)
        si, ti = si[pick], ti[pick]
    coords = torch.cdist(torch.from_numpy(src_w[si]).float(), torch.from_numpy(target[ti]).float())
    fd = torch.sqrt(torch.clamp(2 - 2 * feats[:n][si] @ feats[n:][ti].t(), min=1e-12))
    c = circle_loss(coords, fd, cfg)
    if c is None:
        return None
    out["circle"] = c
    out["feature_match_recall"] = feature_match_recall(feats[:n], feats[n:], source, target, T,
                                                       cfg.overlap_radius, cfg.fmr_radius)
    return out


def _step(model, opt, losses: dict, cfg: TrainConfig) -> None:
    """One optimiser step on the weighted losses of a pair (gradient norm clipped at 10)."""
    import torch

    loss = cfg.w_circle * losses["circle"] + cfg.w_overlap * losses["overlap"] + cfg.w_match * losses["match"]
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    opt.step()


# ----------------------------------------------------------------------------- validation
def validation_trials(n: int, seed: int = 0):
    """Held-out (reference, observed, truth) trials of the default scene's chair/table/sofa models."""
    from ..synth.trials import make_trial

    models = [("chair", None), ("chair", {"arms": True, "back_h": 0.3, "seat_h": 0.48, "seat": 0.5}),
              ("table", None), ("sofa", None)]
    trials = []
    for i in range(n):
        kind, variant = models[i % len(models)]
        keep = (0.1, 0.2, 0.3, 0.5, 0.7)[(i // len(models)) % 5]
        trials.append(make_trial(kind, 900_000 + seed * 1000 + i, keep_fraction=keep, noise=0.005, variant=variant))
    return trials


def real_validation_trials(path, n: int, seed: int = 0):
    """Trials of the real cross-scan pairs in `path`, which must all be of held-out rooms, posed as
    `bench/predator_vs_fpfh.py --real-only` poses them: the observed side where its scan has it, the
    reference side at a random yaw about its centroid (seeded); `n` pairs spread evenly over the
    file (all if fewer)."""
    from ..cli import UsageError
    from ..synth.trials import Trial
    from .pairs import HELD_OUT_ROOMS, in_own_frame, load_real_pairs

    pairs = load_real_pairs(path)
    trained_on = sorted({p["room"] for p in pairs} - set(HELD_OUT_ROOMS))
    if trained_on:
        raise UsageError(f"val_real={path}: holds pairs of the training rooms {', '.join(trained_on)} "
                         f"(validation takes the held-out rooms {', '.join(HELD_OUT_ROOMS)} only)")
    pick = np.unique(np.linspace(0, len(pairs) - 1, min(n, len(pairs))).round().astype(int)) if n > 0 else []
    rng = np.random.default_rng(seed)
    trials = []
    for k in pick:
        p = pairs[int(k)]
        reference, T_map_ref = in_own_frame(p, rng)
        trials.append(Trial(p["nyu40"], int(k), reference, p["target"], T_map_ref, p["target"]))
    return trials


def registration_recall(registrar, trials, rot_deg: float = 5.0, trans_m: float = 0.05) -> tuple[float, list]:
    from ..synth.trials import pose_error

    errs = []
    for i, t in enumerate(trials):
        res = registrar.register(t.reference, t.observed, seed=i)
        errs.append(pose_error(res.transformation, t.T_map_ref, t.reference))
    ok = [r < rot_deg and d < trans_m for r, d in errs]
    return float(np.mean(ok)), errs


# ----------------------------------------------------------------------------- training
def _library(cfg: TrainConfig) -> dict:
    from .pairs import load_reference_meshes, scene_references

    lib = {}
    if cfg.scene:
        lib.update(scene_references(cfg.scene, cfg.scene_seed))
    if cfg.refs:
        lib.update({f"refs/{k}": v for k, v in load_reference_meshes(cfg.refs).items()})
    return lib


def train(cfg: TrainConfig) -> dict:
    """Train (or resume) as the module docstring says; gradients on even when the caller turned
    them off globally (ConceptGraphs' scripts call torch.set_grad_enabled(False) at import)."""
    import torch

    with torch.enable_grad():
        return _train(cfg)


#: what a resumed run must share with the run that wrote its last.pt
RESUME_KEYS = ("preset", "init", "seed", "lr", "rotation", "real_pairs", "p_real", "p_generic")


def _resumable(last: Path, model, cfg: TrainConfig, checkpoint) -> dict:
    """`DIR/last.pt` read as data only (no pickled code), checked to be a training checkpoint of
    this network and of the same run settings; a CheckpointError / UsageError naming the file."""
    from ..cli import UsageError

    data = checkpoint.read(last)
    if data.get("format") != checkpoint.FORMAT or not all(k in data for k in ("optimizer", "scheduler", "iteration")):
        raise checkpoint.CheckpointError(last, "not a resumable training checkpoint of this trainer")
    checkpoint.check_ours(data["state_dict"], model.state_dict(), last)
    before = (data.get("meta") or {}).get("train") or {}
    now = asdict(cfg)
    differ = [k for k in RESUME_KEYS if k in before and before[k] != now.get(k)]
    if differ:
        k = differ[0]
        raise UsageError(f"{last} is a run with {k}={before[k]!r}, not {now.get(k)!r}: resume it with the same "
                         f"settings, or give another out=")
    return data


def _train(cfg: TrainConfig) -> dict:
    import torch
    from tqdm import tqdm

    from ..cli import UsageError
    from ..registration.predator import checkpoint
    from ..registration.predator.model import Predator, preset
    from ..registration.predator.neighbors import build_pyramid, to_torch_batch
    from ..registration.predator.registrar import PredatorRegistrar
    from .pairs import HELD_OUT_ROOMS, PairRecipe, augment_real, generic_shape, load_real_pairs, make_pair

    if not cfg.out:
        raise UsageError("missing out=DIR (where the checkpoints and the log go)")
    for key in ("val_every", "save_every", "log_every", "iterations"):
        if int(getattr(cfg, key)) < 1:
            raise UsageError(f"{key} must be at least 1, got {getattr(cfg, key)}")
    torch.set_num_threads(max(int(cfg.threads), 1))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    library = _library(cfg)
    if not library and cfg.p_generic < 1:
        raise SystemExit("no references: give refs=DIR and/or scene=NAME, or p_generic=1")
    names = sorted(library)

    if cfg.init:
        model, _ = checkpoint.load_model(cfg.init, None if cfg.preset == "small" else cfg.preset)
        model.train()
    else:
        model = Predator(preset(cfg.preset))
    recipe = PairRecipe(dl=model.cfg.first_subsampling_dl, max_points=int(cfg.pair_points), rotation=cfg.rotation,
                        tilt_deg=float(cfg.tilt_deg))
    real = load_real_pairs(cfg.real_pairs) if cfg.real_pairs else []
    leaked = sorted({p["room"] for p in real} & set(HELD_OUT_ROOMS))
    if leaked:
        raise UsageError(f"real_pairs holds pairs of the held-out rooms {', '.join(leaked)} (validation only)")
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_decay)
    start, best, elapsed = 0, -1.0, 0.0
    last = out / "last.pt"
    if last.is_file():
        data = _resumable(last, model, cfg, checkpoint)
        model.load_state_dict(data["state_dict"])
        opt.load_state_dict(data["optimizer"])
        sched.load_state_dict(data["scheduler"])
        start, best, elapsed = int(data["iteration"]), float(data["best"]), float(data["elapsed_s"])
        if start >= int(cfg.iterations):
            print(f"{last} is at iteration {start} already (iterations={cfg.iterations}): nothing to do")
            return {"iterations": start, "best_val_recall": best, "elapsed_s": elapsed}
        print(f"resuming {last} at iteration {start}")
    trials = (real_validation_trials(cfg.val_real, cfg.val_pairs, cfg.seed) if cfg.val_real
              else validation_trials(cfg.val_pairs, cfg.seed))
    val_thresholds = (10.0, 0.10) if cfg.val_real else (5.0, 0.05)   # the real-pairs bench's bar: 10 deg / 10 cm
    log = open(out / "log.jsonl", "a")
    meta = {"train": asdict(cfg), "library": names, "generic_kinds": "synth.shapes (all)",
            "real_rooms": sorted({p["room"] for p in real})}

    def save_last(it):
        checkpoint.save(last, model, meta, {"optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                                            "iteration": it, "best": best, "elapsed_s": elapsed})

    def validate(it):
        nonlocal best
        if not trials:   # val_pairs=0: no validation (best.pt is not written)
            return None
        model.eval()
        rec, errs = registration_recall(PredatorRegistrar.from_model(model, model.cfg.first_subsampling_dl), trials,
                                        *val_thresholds)
        model.train()
        row = {"iteration": it, "val_recall": rec, "val_median_rot": float(np.median([e[0] for e in errs])),
               "elapsed_s": round(elapsed, 1)}
        log.write(json.dumps(row) + "\n")
        log.flush()
        if rec > best:
            best = rec
            checkpoint.save(out / "best.pt", model, dict(meta, iteration=it, val_recall=rec))
        return rec

    t_budget = cfg.minutes * 60.0
    bar = tqdm(range(start, cfg.iterations), initial=start, total=cfg.iterations, desc="predator train")
    model.train()
    it = start
    running: dict = {}
    for it in bar:
        t0 = time.perf_counter()
        rng = np.random.default_rng([cfg.seed, it])
        if real and rng.random() < cfg.p_real:           # (no draw without real pairs: the old stream)
            pair = augment_real(real[int(rng.integers(len(real)))], rng, recipe)
        else:
            mesh = generic_shape(rng) if (rng.random() < cfg.p_generic or not names) else library[names[rng.integers(len(names))]]
            pair = make_pair(mesh, rng, recipe)
        mc = model.cfg
        batch = to_torch_batch(build_pyramid(pair["source"], pair["target"], mc.num_layers,
                                             mc.first_subsampling_dl, mc.conv_radius, mc.neighbor_limits))
        # a pair too small for the coarsest level is skipped, but the iteration still counts
        # (schedule, logging, saving), so a resumed run stays on the same stream and schedule
        usable = len(batch["points"][-1]) >= 4 and int(batch["lengths"][-1].min()) >= 2
        losses = None
        if usable:
            feats, overlap, match = model(batch)
            losses = pair_losses(feats, overlap, match, pair["source"], pair["target"], pair["T"], cfg, rng)
        if losses is not None:
            _step(model, opt, losses, cfg)
            for k in ("circle", "overlap", "match"):
                value = float(losses[k].detach())
                running[k] = 0.95 * running.get(k, value) + 0.05 * value
            running["fmr"] = 0.95 * running.get("fmr", losses["feature_match_recall"]) + 0.05 * losses["feature_match_recall"]
            bar.set_postfix({k: f"{v:.3f}" for k, v in running.items()})
        sched.step()
        elapsed += time.perf_counter() - t0
        done = it + 1
        if done % max(int(cfg.log_every), 1) == 0:
            log.write(json.dumps({"iteration": done, **{k: round(v, 4) for k, v in running.items()},
                                  "lr": sched.get_last_lr()[0], "elapsed_s": round(elapsed, 1)}) + "\n")
            log.flush()
        if done % cfg.val_every == 0:
            validate(done)
        if done % cfg.save_every == 0:
            save_last(done)
        if elapsed > t_budget:
            print(f"time budget of {cfg.minutes} min spent at iteration {done}")
            break
    else:
        done = cfg.iterations
    if done % cfg.val_every != 0:
        validate(done)
    save_last(done)
    log.close()
    return {"iterations": done, "best_val_recall": best, "elapsed_s": elapsed}


# ----------------------------------------------------------------------------- single-pair overfit
def overfit_pair(cfg: TrainConfig, dl: float) -> dict:
    """The fixed pair of `overfit`: drawn like a training pair (default `PairRecipe`: partial,
    noisy target in an independent random pose) from generator (seed, 0), at most
    `overfit_points` points per cloud."""
    from .pairs import PairRecipe, generic_shape, make_pair

    rng = np.random.default_rng([cfg.seed, 0])
    library = _library(cfg) if cfg.p_generic < 1 else {}
    names = sorted(library)
    mesh = library[names[rng.integers(len(names))]] if names else generic_shape(rng)
    return make_pair(mesh, rng, PairRecipe(dl=dl, max_points=int(cfg.overfit_points)))


def overfit(cfg: TrainConfig, pair: dict | None = None, model=None, verbose: bool = True) -> dict:
    """The single-pair overfit (module docstring), gradients on whatever the caller's global mode."""
    import torch

    with torch.enable_grad():
        return _overfit(cfg, pair, model, verbose)


def _overfit(cfg: TrainConfig, pair: dict | None = None, model=None, verbose: bool = True) -> dict:
    """Train on ONE pair for `cfg.iterations` steps; the recall curve of that pair.

    Returns {"curve": [{"iteration", "loss", "circle", "overlap", "match", "recall"}, ...],
    "initial_recall", "final_recall", "points": (n_source, n_target), "elapsed_s"}; `recall` is
    `feature_match_recall` (radius `fmr_radius`) of the network's features after `iteration`
    updates (logged every `log_every` iterations and after the last one). The same losses,
    correspondences and optimiser as `train`, without the learning-rate schedule. A trainer
    that cannot take this close to 1 in a few hundred iterations has a bug, not too little
    compute. With `out=DIR` also writes DIR/overfit.jsonl and DIR/overfit.pt (our weights format)."""
    import torch

    from ..registration.predator import checkpoint
    from ..registration.predator.model import Predator, preset
    from ..registration.predator.neighbors import build_pyramid, to_torch_batch

    torch.set_num_threads(max(int(cfg.threads), 1))
    torch.manual_seed(cfg.seed)
    if model is None:
        model = (checkpoint.load_model(cfg.init, None if cfg.preset == "small" else cfg.preset)[0] if cfg.init
                 else Predator(preset(cfg.preset)))
    model.train()
    mc = model.cfg
    if pair is None:
        pair = overfit_pair(cfg, mc.first_subsampling_dl)
    src, tgt, T = pair["source"], pair["target"], pair["T"]
    batch = to_torch_batch(build_pyramid(src, tgt, mc.num_layers, mc.first_subsampling_dl, mc.conv_radius,
                                         mc.neighbor_limits))
    n = len(src)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    every = max(int(cfg.log_every), 1)
    log = None
    if cfg.out:
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        log = open(Path(cfg.out) / "overfit.jsonl", "w")
    curve: list[dict] = []

    def record(it, feats, losses):
        recall = losses["feature_match_recall"] if losses is not None else \
            feature_match_recall(feats[:n], feats[n:], src, tgt, T, cfg.overlap_radius, cfg.fmr_radius)
        row = {"iteration": it, "recall": round(recall, 4)}
        if losses is not None:
            row.update({k: round(float(losses[k].detach()), 4) for k in ("circle", "overlap", "match")})
            row["loss"] = round(row["circle"] + row["overlap"] + row["match"], 4)
        curve.append(row)
        if verbose:
            print(json.dumps(row), flush=True)
        if log is not None:
            log.write(json.dumps(row) + "\n")
            log.flush()

    t0 = time.perf_counter()
    for it in range(int(cfg.iterations)):
        rng = np.random.default_rng([cfg.seed, it])
        feats, overlap, match = model(batch)
        losses = pair_losses(feats, overlap, match, src, tgt, T, cfg, rng)
        if losses is None:
            raise ValueError("the overfit pair has too few correspondences; pick another seed")
        if it % every == 0:
            record(it, feats, losses)   # the state after `it` updates
        _step(model, opt, losses, cfg)
    with torch.no_grad():
        feats, overlap, match = model(batch)
        losses = pair_losses(feats, overlap, match, src, tgt, T, cfg, np.random.default_rng([cfg.seed, cfg.iterations]))
    record(int(cfg.iterations), feats, losses)
    elapsed = time.perf_counter() - t0
    if log is not None:
        log.close()
        checkpoint.save(Path(cfg.out) / "overfit.pt", model, {"overfit": asdict(cfg)})
    return {"curve": curve, "initial_recall": curve[0]["recall"], "final_recall": curve[-1]["recall"],
            "points": (len(src), len(tgt)), "elapsed_s": round(elapsed, 1)}


USAGE = ("python -m conceptgraphs_refobj.training.predator out=DIR [refs=LIB_DIR] [iterations=N] ... | "
         "overfit=true [iterations=N]")


def parse_args(argv: list[str]) -> TrainConfig:
    """`key=value` words -> TrainConfig, through the shared parser (unknown keys refused)."""
    from ..cli import as_type_of, parse_kv

    defaults = TrainConfig()
    args = parse_kv(argv, {f.name: None for f in fields(TrainConfig)})
    return TrainConfig(**{k: as_type_of(args, k, getattr(defaults, k)) for k in args})


def main(argv: list[str] | None = None) -> int:
    from ..cli import run_command

    def body():
        cfg = parse_args(sys.argv[1:] if argv is None else argv)
        if cfg.overfit:
            result = overfit(cfg)
            summary = {k: v for k, v in result.items() if k != "curve"}
            summary["recall_curve"] = [(r["iteration"], r["recall"]) for r in result["curve"]]
        else:
            summary = train(cfg)
        print(json.dumps(summary))
        return 0

    return run_command("training.predator", USAGE, body)


if __name__ == "__main__":
    sys.exit(main())
