"""PREDATOR features of a pair of clouds, and the preprocessing the registrar shares.

Command::

    python -m conceptgraphs_refobj.registration.predator.features weights=W preset=indoor \\
        source=SRC.npy target=TGT.npy out=OUT.npz [limits=41,38,36,35] [subsample=auto|true|false] \\
        [style=official|ours] [threads=N]

writes ``feats`` (N_src + N_tgt rows, source first, each cloud in its input order),
``overlap``, ``saliency`` (matchability), ``lengths`` (levels x 2: points per level and
cloud) and ``limits`` (the neighbour limits used). Rows are in input order only when no
level-0 subsampling happened (`subsample=false`, or `auto` that found the cloud already at
the voxel); otherwise they follow the subsampled points, written as ``points``.

Defaults: `style=official` (the official preprocessing conventions, see `neighbors`),
`limits` calibrated on the pair as the official demo does, `subsample=auto`: a cloud is
grid-subsampled at the network's first voxel unless that would keep >= 90 % of its points
(it is then already at the voxel and is used as it is, like the official demo's fragments;
`subsample=false` forces that, `subsample=true` always subsamples).

Bad input (a missing or unreadable file, not an (N, 3) array, a non-finite value, an
unknown key) exits with status 2 and one line naming the file or the key.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ...cli import UsageError, as_int
from ...errors import InputError, RefobjError
from .neighbors import (UNCAPPED, cloud_pyramid, grid_subsample, limits_from_histogram, neighbor_histogram,
                        stack_pyramids, truncate_pyramid)

SUBSAMPLE_MODES = (True, False, "auto")
#: `subsample=auto` skips the level-0 grid when it would keep at least this share of the points
AUTO_KEEP = 0.9


def subsample_cloud(points: np.ndarray, dl: float, style: str, subsample) -> np.ndarray:
    """Level-0 points: the grid subsampling at `dl` (True), the points as they are (False), or
    (auto) the points as they are when the grid would keep >= AUTO_KEEP of them."""
    if subsample not in SUBSAMPLE_MODES:
        raise ValueError(f"subsample must be true, false or auto, got {subsample!r}")
    dtype = np.float32 if style == "official" else np.float64
    if subsample is False:
        return np.asarray(points, dtype=dtype)
    sub = grid_subsample(points, dl, style)
    if subsample == "auto" and len(sub) >= AUTO_KEEP * len(points):
        return np.asarray(points, dtype=dtype)
    return sub


def prepare_cloud(points: np.ndarray, cfg, style: str = "official", subsample=True, max_points: int | None = None,
                  seed: int = 0, scale: float = 1.0) -> dict:
    """One cloud ready for the network: {"points" (level 0, network scale), "pyramid", "hist"}.

    official: the pyramid holds the full, uncapped neighbour lists (cut to the limits when
    the pair is stacked, `pair_batch`) and `hist` their sizes for the official calibration.
    ours: lists capped at cfg.neighbor_limits, `hist` None. `max_points`: a seeded random
    subset when the cloud has more (the official loader caps at 30,000)."""
    sub = subsample_cloud(np.asarray(points, np.float64) * scale, cfg.first_subsampling_dl, style, subsample)
    if max_points is not None and len(sub) > max_points:
        keep = np.random.default_rng(seed).choice(len(sub), int(max_points), replace=False)
        sub = sub[np.sort(keep)]
    if style == "official":
        pyr = cloud_pyramid(sub, cfg.num_layers, cfg.first_subsampling_dl, cfg.conv_radius, [UNCAPPED], style)
        hist = neighbor_histogram(pyr)
    else:
        pyr = cloud_pyramid(sub, cfg.num_layers, cfg.first_subsampling_dl, cfg.conv_radius, cfg.neighbor_limits)
        hist = None
    return {"points": sub, "pyramid": pyr, "hist": hist}


def pair_limits(a: dict, b: dict, limits=None, keep_ratio: float = 0.8) -> list[int] | None:
    """The given limits, or (official clouds) the official calibration on the pair."""
    if limits is not None:
        return [int(v) for v in limits]
    if a["hist"] is None or b["hist"] is None:
        return None
    return limits_from_histogram(a["hist"] + b["hist"], keep_ratio)


def pair_batch(a: dict, b: dict, limits=None) -> tuple[dict, list[int] | None]:
    """(stacked numpy pyramid of the pair, a first; the limits used)."""
    lim = pair_limits(a, b, limits)
    pa, pb = a["pyramid"], b["pyramid"]
    if lim is not None:
        if len(lim) != len(pa["points"]):
            raise ValueError(f"limits has {len(lim)} values, the network has {len(pa['points'])} levels")
        pa, pb = truncate_pyramid(pa, lim), truncate_pyramid(pb, lim)
    return stack_pyramids(pa, pb), lim


def forward(model, pyramid: dict, device="cpu", threads: int | None = None):
    """(feats, overlap, saliency) as float32 numpy for a stacked pyramid (no grad; the model as it is, eval mode for inference)."""
    import torch

    from .neighbors import to_torch_batch

    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        with torch.no_grad():
            feats, overlap, saliency = model(to_torch_batch(pyramid, device))
    finally:
        torch.set_num_threads(previous)
    return feats.cpu().numpy(), overlap.cpu().numpy(), saliency.cpu().numpy()


def pair_features(model, cfg, source: np.ndarray, target: np.ndarray, limits=None, subsample=True,
                  style: str = "official", device="cpu", threads: int | None = None) -> dict:
    """Everything the command writes, as a dict of numpy arrays."""
    a = prepare_cloud(source, cfg, style, subsample)
    b = prepare_cloud(target, cfg, style, subsample)
    pyr, lim = pair_batch(a, b, limits)
    feats, overlap, saliency = forward(model, pyr, device, threads)
    return {"feats": feats, "overlap": overlap, "saliency": saliency,
            "lengths": np.stack(pyr["lengths"]).astype(np.int64),
            "limits": np.asarray(lim if lim is not None else cfg.neighbor_limits, dtype=np.int64),
            "points": pyr["points"][0].astype(np.float32)}


# ----------------------------------------------------------------------------- command line
KEYS = {"weights": None, "preset": None, "source": None, "target": None, "out": None, "limits": None,
        "subsample": "auto", "style": "official", "threads": None, "device": "cpu"}
REQUIRED = ("weights", "source", "target", "out")


def parse_args(argv: list[str]) -> dict:
    from ...cli import parse_kv

    values = dict(KEYS)
    values.update(parse_kv(argv, KEYS, required=REQUIRED))
    sub = str(values["subsample"]).lower()
    if sub not in ("true", "false", "auto"):
        raise UsageError(f"subsample must be true, false or auto, got '{values['subsample']}'")
    values["subsample"] = {"true": True, "false": False, "auto": "auto"}[sub]
    if values["style"] not in ("official", "ours"):
        raise UsageError(f"style must be official or ours, got '{values['style']}'")
    if values["limits"] is not None:
        try:
            values["limits"] = [int(v) for v in values["limits"].split(",")]
        except ValueError:
            raise UsageError(f"limits must be comma-separated integers, got '{values['limits']}'") from None
        if any(v < 1 for v in values["limits"]):
            raise UsageError(f"limits must be >= 1, got {values['limits']}")
    if values["threads"] is not None:
        values["threads"] = as_int(values, "threads")
    if values["preset"] in ("", "null", "none"):
        values["preset"] = None
    return values


def load_cloud(path) -> np.ndarray:
    """An (N >= 1, 3) finite float array from a .npy file, or InputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "point cloud file not found")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a bad input
        raise InputError(path, f"not a readable .npy array ({exc.__class__.__name__}: {exc})") from exc
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise InputError(path, f"expected an (N, 3) point array, got shape {getattr(arr, 'shape', None)}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise InputError(path, f"expected real numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise InputError(path, f"{int(bad.sum())} points with NaN or infinite coordinates (first: row {int(np.argmax(bad))})")
    return arr


USAGE = ("python -m conceptgraphs_refobj.registration.predator.features weights=W source=SRC.npy "
         "target=TGT.npy out=OUT.npz [preset=indoor] [limits=41,38,36,35] [subsample=auto|true|false]")


def main(argv: list[str] | None = None) -> int:
    from ...cli import run_command

    def body():
        try:
            args = parse_args(sys.argv[1:] if argv is None else argv)
            for key in ("source", "target", "weights"):
                if Path(args["out"]).resolve() == Path(args[key]).resolve():
                    raise InputError(Path(args["out"]), f"out is the {key} file; refusing to replace it")
            source, target = load_cloud(args["source"]), load_cloud(args["target"])
            from .checkpoint import load_model

            model, cfg = load_model(Path(args["weights"]), args["preset"], args["device"])
            out = pair_features(model, cfg, source, target, args["limits"], args["subsample"], args["style"],
                                args["device"], args["threads"])
        except ValueError as exc:          # the network's own checks (sizes, limits)
            raise RefobjError(str(exc)) from None
        from ...io.atomic import atomic_write

        path = Path(args["out"])
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path, "wb") as fh:
            np.savez(fh, **out)
        sizes = "; ".join(f"L{l} {int(a)}+{int(b)}" for l, (a, b) in enumerate(out["lengths"]))
        print(f"wrote {path}: {len(out['feats'])} rows; levels {sizes}; limits {out['limits'].tolist()}")
        return 0

    return run_command("features", USAGE, body)


if __name__ == "__main__":
    sys.exit(main())
