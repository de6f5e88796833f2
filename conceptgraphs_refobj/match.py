"""Candidate matching: which map objects may be which reference.

Semantic similarity ranks the candidates, geometry decides (per reference r, object o,
similarity s(r, o) = cosine; background objects are never candidates):
  1. s(r, o) >= top(r) - window, top(r) the best similarity of r over the map's objects
     (the reference's own best match and everything about as close: "coffee table" finds
     `table`, "bedside table" finds `nightstand` and also `table`; the size gate and the
     registration tell them apart), or s(r, o) >= strong_similarity (clearly the same thing,
     however close the best match is: a caption "a wooden chair" for "chair"),
  2. s(r, o) >= min_similarity                         (a low absolute floor: nothing unrelated)
  3. s(r, o) >= s(r', o) + margin for every reference r' with a *different*
     label                                            (o is most like r's label)
  4. at most `top_k` candidates per reference, by similarity (None: no limit)

Why not the paper's "2.7": a cosine lies in [-1, 1], so 2.7 is no cosine
threshold (most likely a logit or a typo). Cosine levels also differ by space:
text-text MiniLM similarities of synonyms are ~0.85, CLIP image-text
similarities of a correct label ~0.25-0.35. Rule 2 (argmax with a margin) is what
transfers between spaces; rule 1 is a per-space floor set in the embedder config.

Why a window and not a floor: how close a paraphrase scores depends on the words, not on
whether it is right (MiniLM: "coffee table"-"table" 0.66, "office chair"-"desk" 0.69), so a
fixed floor either misses paraphrases or admits neighbours; the rank within the map does not.

Which features are compared ("rule used", logged and reported):
  * ``clip``: the map's `clip_ft` against the reference labels embedded by the
    same CLIP model (only when the embedder's space is the map's feature space);
  * ``text``: reference labels against each object's `class_name` and captions,
    all embedded by the configured embedder (best text counts);
  * ``none`` (geometry only): every reference against every object that passes the size
    gate. `auto` falls back to it when the map has neither usable `clip_ft` nor class
    names or captions (class-agnostic maps, e.g. the mapper's `DepthEdgeSegmenter`).

Size gate: the candidate's principal extents (sorted) must fit inside the
reference's within `size_tolerance` (relative) + `size_abs_tolerance` (m), and its
largest extent must be at least `min_extent_ratio` of the reference's. A segment larger than
that but within `split_max_ratio` x the reference's extents is an *oversize* candidate: it may
hold the object and something else (a patch of floor, a neighbour), and the stage judges it on
the part the placed model explains (see `verify.py`, split).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from .errors import EmbeddingSpaceError
from .geometry import pca_extents

log = logging.getLogger(__name__)

FEATURE_MODES = ("auto", "clip", "text", "none")


@dataclass
class Candidate:
    ref_index: int
    object_index: int
    similarity: float
    rule: str
    oversize: bool = False     # larger than the reference: judged on the part the model explains (split)


@dataclass
class Rejection:
    ref_index: int
    object_index: int
    similarity: float
    reason: str


@dataclass
class MatchResult:
    rule: str
    candidates: list[Candidate] = field(default_factory=list)
    rejected: list[Rejection] = field(default_factory=list)
    similarity: np.ndarray | None = None  # (n_refs, n_objects)


class Matcher:
    def __init__(self, feature: str = "auto", min_similarity: float = 0.35, clip_min_similarity: float = 0.2,
                 window: float = 0.1, clip_window: float = 0.03, strong_similarity: float = 0.75,
                 margin: float = 0.02, top_k: int | None = None, use_captions: bool = True,
                 map_feature_space: str = "open_clip:ViT-H-14:laion2b_s32b_b79k",
                 size_tolerance: float = 0.25, size_abs_tolerance: float = 0.05,
                 min_extent_ratio: float = 0.2, min_points: int = 30, split_max_ratio: float = 2.0):
        if feature not in FEATURE_MODES:
            raise ValueError(f"matcher.feature must be one of {FEATURE_MODES}, got '{feature}'")
        self.feature = feature
        self.min_similarity = float(min_similarity)
        self.clip_min_similarity = float(clip_min_similarity)
        if window < 0 or clip_window < 0:
            raise ValueError("matcher.window and matcher.clip_window must be >= 0")
        self.window = float(window)
        self.clip_window = float(clip_window)
        self.strong_similarity = float(strong_similarity)
        self.margin = float(margin)
        self.top_k = None if top_k in (None, 0) else int(top_k)
        self.use_captions = bool(use_captions)
        self.map_feature_space = map_feature_space
        self.size_tolerance = float(size_tolerance)
        self.size_abs_tolerance = float(size_abs_tolerance)
        self.min_extent_ratio = float(min_extent_ratio)
        self.min_points = int(min_points)
        if split_max_ratio < 0:
            raise ValueError(f"matcher.split_max_ratio must be >= 0 (0: no oversize candidates), got {split_max_ratio}")
        self.split_max_ratio = float(split_max_ratio)

    # -- semantic ----------------------------------------------------------------------
    def _clip_usable(self, objects, embedder) -> tuple[bool, str]:
        if not getattr(embedder, "multimodal", False):
            return False, f"embedder space '{embedder.space}' holds no image features"
        if embedder.space != self.map_feature_space:
            return False, f"map features are '{self.map_feature_space}', embedder is '{embedder.space}'"
        dims = {o.clip_ft.shape[0] for o in objects if o.usable and o.clip_ft is not None}
        if not dims:
            return False, "map objects carry no clip_ft"
        if len(dims) > 1:
            return False, f"map clip_ft have mixed dimensions {sorted(dims)}"
        return True, ""

    @staticmethod
    def _has_text(objects, use_captions: bool) -> bool:
        return any(o.usable and (o.class_name.strip() or (use_captions and o.captions)) for o in objects)

    def similarities(self, objects, refs, embedder) -> tuple[np.ndarray, str]:
        if self.feature == "none":
            return np.zeros((len(refs), len(objects)), np.float32), "none"
        if embedder is None:
            if self.feature == "auto":
                return np.zeros((len(refs), len(objects)), np.float32), "none"
            raise EmbeddingSpaceError(f"matcher.feature={self.feature} needs an embedder")
        use_clip, why = self._clip_usable(objects, embedder)
        if self.feature == "clip" and not use_clip:
            raise EmbeddingSpaceError(f"matcher.feature=clip but {why}")
        labels = [r.label for r in refs]
        if self.feature == "clip" or (self.feature == "auto" and use_clip):
            ref_vec = embedder.embed_labels(labels)
            sims = np.full((len(refs), len(objects)), -1.0, np.float32)
            for j, o in enumerate(objects):
                if o.usable and o.clip_ft is not None:
                    if o.clip_ft.shape[0] != ref_vec.shape[1]:
                        raise EmbeddingSpaceError(
                            f"object {o.index} clip_ft is {o.clip_ft.shape[0]}-d, '{embedder.space}' is {ref_vec.shape[1]}-d")
                    v = o.clip_ft / max(np.linalg.norm(o.clip_ft), 1e-12)
                    sims[:, j] = ref_vec @ v
            return sims, "clip"
        if self.feature == "auto" and not self._has_text(objects, self.use_captions):
            log.info("matching on geometry only: the map has no usable clip_ft (%s) and no class names or "
                     "captions", why)
            return np.zeros((len(refs), len(objects)), np.float32), "none"
        if self.feature == "auto":
            log.info("matching on text (class names%s): %s", " and captions" if self.use_captions else "", why)
        per_object = []
        for o in objects:
            texts = [o.class_name] if o.class_name else []
            if self.use_captions:
                texts += o.captions[:5]
            per_object.append(texts if o.usable else [])
        # one batched encoder call for every distinct text (the embedder memoises them)
        embedder.embed_texts(list(dict.fromkeys([*labels, *(t for texts in per_object for t in texts)])))
        ref_vec = embedder.embed_texts(labels)
        sims = np.full((len(refs), len(objects)), -1.0, np.float32)
        for j, texts in enumerate(per_object):
            if texts:
                sims[:, j] = (ref_vec @ embedder.embed_texts(texts).T).max(axis=1)
        return sims, "text"

    # -- geometry ------------------------------------------------------------------------
    def size_check(self, obj_points: np.ndarray, ref_extents: np.ndarray) -> str:
        """'' when the candidate fits the reference, else the reason."""
        if len(obj_points) < self.min_points:
            return f"only {len(obj_points)} points (< {self.min_points})"
        ext = pca_extents(obj_points)
        limit = ref_extents * (1 + self.size_tolerance) + self.size_abs_tolerance
        if np.any(ext > limit):
            return (f"larger than the reference: extents {np.round(ext, 2).tolist()} m > "
                    f"{np.round(limit, 2).tolist()} m allowed")
        if ext[0] < self.min_extent_ratio * ref_extents[0]:
            return (f"too small a part: largest extent {ext[0]:.2f} m < {self.min_extent_ratio:.2f} x "
                    f"{ref_extents[0]:.2f} m")
        return ""

    def oversize_ok(self, obj_points: np.ndarray, ref_extents: np.ndarray) -> bool:
        """A segment larger than the reference that may still hold it, with something else
        (floor, a neighbour): every extent within `split_max_ratio` x the reference's (plus
        the absolute tolerance). Such a candidate is judged on the part the model explains."""
        if self.split_max_ratio <= 0:
            return False
        ext = pca_extents(obj_points)
        return bool(np.all(ext <= ref_extents * self.split_max_ratio + self.size_abs_tolerance))

    def match(self, objects, refs, embedder) -> MatchResult:
        sims, rule = self.similarities(objects, refs, embedder)
        floor = self.clip_min_similarity if rule == "clip" else self.min_similarity
        window = self.clip_window if rule == "clip" else self.window
        labels = np.array([r.label.strip().lower() for r in refs])
        ref_ext = [pca_extents(r.points) for r in refs]
        result = MatchResult(rule=rule, similarity=sims)
        eligible = [j for j, o in enumerate(objects) if o.usable and not o.is_background]
        for i, ref in enumerate(refs):
            other = labels != labels[i]
            top = max((float(sims[i, j]) for j in eligible), default=-1.0)
            passing = []
            for j in eligible:
                o = objects[j]
                s = float(sims[i, j])
                if rule != "none":
                    if s < floor:
                        continue
                    if s < top - window and (rule == "clip" or s < self.strong_similarity):
                        result.rejected.append(Rejection(i, j, s, f"ranks below the reference's best match "
                                                                  f"(sim {top:.2f} - window {window:.2f})"))
                        continue
                    rival = float(sims[other, j].max()) if other.any() else -1.0
                    if s < rival + self.margin:
                        result.rejected.append(Rejection(i, j, s, f"closer to another reference label (sim {rival:.2f})"))
                        continue
                why = self.size_check(o.points, ref_ext[i])
                if why.startswith("larger") and self.oversize_ok(o.points, ref_ext[i]):
                    passing.append(Candidate(i, j, s, rule, oversize=True))
                    continue
                if why:
                    result.rejected.append(Rejection(i, j, s, why))
                    continue
                passing.append(Candidate(i, j, s, rule))
            passing.sort(key=lambda c: (-c.similarity, c.object_index))
            if self.top_k is not None:
                for c in passing[self.top_k:]:
                    result.rejected.append(Rejection(i, c.object_index, c.similarity, f"beyond top_k={self.top_k}"))
                passing = passing[: self.top_k]
            result.candidates.extend(passing)
        log.info("candidate matching by %s: %d candidate pair(s)", rule, len(result.candidates))
        return result
