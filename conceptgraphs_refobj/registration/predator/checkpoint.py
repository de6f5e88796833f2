"""PREDATOR weights: official checkpoints (prs-eth/OverlapPredator) and our own format.

Official checkpoints are torch pickles ``{"state_dict": {...}, ...}`` whose keys
follow the reference code's module tree (``encoder_blocks.3.KPConv.weights``,
``gnn.layers.1.attn.proj.0.weight``, ...). `official_to_ours` renames them to
this package's tree; every unknown or missing key and every shape mismatch is
an error naming the key and the file.

Our format: ``{"format": FORMAT, "config": PredatorConfig.to_dict(), "state_dict": ...,
"meta": {...}}``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

from ...errors import InputError

log = logging.getLogger(__name__)

FORMAT = "conceptgraphs_refobj.predator/1"

# (official pattern, our replacement); applied in order, first match wins
_RULES = [
    (r"^epsilon$", "temperature_logit"),
    (r"^bottle\.(weight|bias)$", r"bottleneck.\1"),
    (r"^proj_gnn\.(weight|bias)$", r"attention_proj.\1"),
    (r"^proj_score\.(weight|bias)$", r"coarse_score.\1"),
    (r"^gnn\.layers\.(\d+)\.(conv[123]\.weight)$", r"attention.layers.\1.\2"),
    (r"^gnn\.layers\.(\d+)\.attn\.(merge|proj\.[012])\.(weight|bias)$", r"attention.layers.\1.attn.\2.\3"),
    (r"^gnn\.layers\.(\d+)\.mlp\.([03])\.(weight|bias)$", r"attention.layers.\1.mlp.\2.\3"),
    (r"^encoder_blocks\.(\d+)\.KPConv\.(weights|kernel_points)$", r"encoder.\1.conv.\2"),
    (r"^encoder_blocks\.(\d+)\.unary1\.mlp\.weight$", r"encoder.\1.unary1.linear.weight"),
    (r"^encoder_blocks\.(\d+)\.unary2\.mlp\.weight$", r"encoder.\1.unary2.linear.weight"),
    (r"^encoder_blocks\.(\d+)\.unary_shortcut\.mlp\.weight$", r"encoder.\1.shortcut.linear.weight"),
    (r"^decoder_blocks\.(\d+)\.mlp\.weight$", r"decoder.\1.linear.weight"),
]


class CheckpointError(InputError):
    """A weights file that does not fit the network."""


def official_key(key: str) -> str | None:
    """Our name for an official key, or None when it has no counterpart."""
    for pattern, repl in _RULES:
        if re.match(pattern, key):
            return re.sub(pattern, repl, key)
    return None


def ours_to_official(key: str) -> str:
    """The official name of one of our keys (the inverse of `official_key`)."""
    inverse = [
        (r"^temperature_logit$", "epsilon"),
        (r"^bottleneck\.", "bottle."),
        (r"^attention_proj\.", "proj_gnn."),
        (r"^coarse_score\.", "proj_score."),
        (r"^attention\.layers\.", "gnn.layers."),
        (r"^encoder\.(\d+)\.conv\.", r"encoder_blocks.\1.KPConv."),
        (r"^encoder\.(\d+)\.shortcut\.linear\.", r"encoder_blocks.\1.unary_shortcut.mlp."),
        (r"^encoder\.(\d+)\.(unary[12])\.linear\.", r"encoder_blocks.\1.\2.mlp."),
        (r"^decoder\.(\d+)\.linear\.", r"decoder_blocks.\1.mlp."),
    ]
    for pattern, repl in inverse:
        if re.match(pattern, key):
            return re.sub(pattern, repl, key)
    raise KeyError(key)


def official_to_ours(state: dict, expected: dict, source: str | Path | None = None) -> dict:
    """Rename an official state dict to ours, checking it against `expected` (our state_dict()).

    Raises CheckpointError naming the key (and `source`) on an unknown key, a
    missing key or a shape mismatch."""
    out = {}
    for key, value in state.items():
        k = key[7:] if key.startswith("module.") else key   # saved from DataParallel
        ours = official_key(k)
        if ours is None or ours not in expected:
            raise CheckpointError(source, f"unknown key '{key}' in the official checkpoint (no counterpart in this network)")
        if tuple(value.shape) != tuple(expected[ours].shape):
            raise CheckpointError(source, f"key '{key}' has shape {tuple(value.shape)}, the network expects "
                                          f"{tuple(expected[ours].shape)} (wrong preset?)")
        out[ours] = value
    missing = [ours_to_official(k) for k in expected if k not in out]
    if missing:
        raise CheckpointError(source, f"missing key '{missing[0]}' in the official checkpoint"
                                      + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
    return out


def check_ours(state: dict, expected: dict, source: str | Path | None = None) -> None:
    for key, value in state.items():
        if key not in expected:
            raise CheckpointError(source, f"unknown key '{key}' in the checkpoint")
        if tuple(value.shape) != tuple(expected[key].shape):
            raise CheckpointError(source, f"key '{key}' has shape {tuple(value.shape)}, the network expects "
                                          f"{tuple(expected[key].shape)}")
    missing = [k for k in expected if k not in state]
    if missing:
        raise CheckpointError(source, f"missing key '{missing[0]}' in the checkpoint"
                                      + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))


def read(path: str | Path) -> dict:
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "PREDATOR weights file not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a bad input
        raise CheckpointError(path, f"not a readable torch checkpoint ({exc.__class__.__name__}: {exc})") from exc
    if not isinstance(data, dict) or "state_dict" not in data:
        raise CheckpointError(path, "not a PREDATOR checkpoint (no 'state_dict')")
    return data


def _arch(cfg) -> str:
    """A network's shape in a few words, for messages."""
    d = cfg.to_dict()
    keys = [k for k in ("num_layers", "first_feats_dim", "final_feats_dim") if k in d]
    return ", ".join(f"{k} {d[k]}" for k in keys) or "its own settings"


def load_model(path: str | Path, preset: str | None = None, device: str = "cpu"):
    """(model in eval mode, config) from our format, or an official checkpoint with `preset`."""
    from .model import Predator, PredatorConfig
    from .model import preset as make_preset

    data = read(path)
    if data.get("format") == FORMAT:
        cfg = PredatorConfig.from_dict(data["config"])
        if preset is not None and cfg != make_preset(preset):
            log.warning("%s: preset '%s' is not used: the file carries its own network (%s, not %s)", path, preset,
                        _arch(cfg), _arch(make_preset(preset)))
        model = Predator(cfg)
        check_ours(data["state_dict"], model.state_dict(), path)
        model.load_state_dict(data["state_dict"])
    else:
        if preset is None:
            raise CheckpointError(path, "an official checkpoint needs preset=indoor|modelnet|...")
        cfg = make_preset(preset)
        model = Predator(cfg)
        model.load_state_dict(official_to_ours(data["state_dict"], model.state_dict(), path))
    return model.to(device).eval(), cfg


def save(path: str | Path, model, meta: dict | None = None, extra: dict | None = None) -> Path:
    """Our format; `extra` (optimizer state, iteration) is for resumable training checkpoints."""
    import torch

    from ...io.atomic import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": FORMAT, "config": model.cfg.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, "meta": meta or {}}
    data.update(extra or {})
    with atomic_write(path, "wb") as fh:
        torch.save(data, fh)
    return path
