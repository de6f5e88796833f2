"""Run the stage on a live ConceptGraphs object list, in place (the host pipeline's view).

`refine_objects` is a `RefineSession.refine_live` with the host's CLIP as the embedder
(`io/live.py` reads and writes the live objects: same dicts, no key added, no object removed
or reordered, so `MapEdgeMapping` indices stay valid). The report goes to the caller, who
keeps it at map level (e.g. beside `objects` when saving).

For a fork, the explicit call after the frame loop and before caption consolidation is::

    report = refine_objects(objects, cfg.refine, clip_model=clip_model, clip_tokenizer=clip_tokenizer)
"""

from __future__ import annotations


def model_device(model) -> str:
    """The device a torch model's weights are on ("cpu" when it has none)."""
    try:
        return str(next(iter(model.parameters())).device)
    except (AttributeError, StopIteration, TypeError):
        return "cpu"


def host_embedder(refine_cfg, clip_model, clip_tokenizer):
    """The host's already-loaded CLIP as the stage's embedder, on the device the host put it on
    (upstream moves it to `cfg.device`), when `refine.use_host_clip` (default) and the host
    hands one over; otherwise None: the configured `refine.embedder` is built."""
    import logging

    from .embed.openclip import OpenClipEmbedder

    log = logging.getLogger(__name__)
    if clip_model is None:
        return None
    if not refine_cfg.get("use_host_clip", True):
        log.info("refine.use_host_clip=false: the configured refine.embedder is used, not the host's CLIP")
        return None
    emb = refine_cfg.get("embedder", {}) or {}
    is_clip = str(emb.get("_target_", "")).endswith("OpenClipEmbedder")
    device = model_device(clip_model)
    log.info("the host's CLIP model (on %s) embeds the reference labels (refine.use_host_clip=true)", device)
    return OpenClipEmbedder(model_name=emb.get("model_name", "ViT-H-14") if is_clip else "ViT-H-14",
                            pretrained=emb.get("pretrained", "laion2b_s32b_b79k") if is_clip else "laion2b_s32b_b79k",
                            prompt=emb.get("prompt", "an image of {}") if is_clip else "an image of {}",
                            device=device, model=clip_model, tokenizer=clip_tokenizer)


def refine_objects(objects, refine_cfg, library=None, clip_model=None, clip_tokenizer=None,
                   map_voxel: float | None = None):
    """The host call: refine `objects` in place; returns the RefineReport.

    `refine_cfg` is the composed `cfg.refine` node; `library` defaults to
    `refine_cfg.refs`. With `clip_model`/`clip_tokenizer` (the host's open_clip
    objects) reference labels are embedded in the map's CLIP space.
    """
    from .config import as_flag, build_stage, checked_stage_node
    from .session import RefineSession

    refine_cfg = checked_stage_node(refine_cfg)       # `+refine=on` without our config group: a string
    if not as_flag(refine_cfg, "enabled", True):
        return None
    embedder = host_embedder(refine_cfg, clip_model, clip_tokenizer)
    if library is not None:
        session = RefineSession(refine_cfg, build_stage(refine_cfg, embedder=embedder), library)
    else:
        if not refine_cfg.get("refs"):
            from .errors import ConfigError

            raise ConfigError("refine.refs is not set: pass refine.refs=/path/to/library (a folder with refs.yaml)")
        session = RefineSession.from_config(refine_cfg, refine_cfg.refs, embedder=embedder)
    return session.refine_live(objects, map_voxel=map_voxel)
