"""Candidate matching: which map objects may be which reference.

Semantic similarity ranks the candidates, geometry decides (per reference r, object o,
similarity s(r, o) = cosine; background objects are never candidates):
  (a) s(r, o) >= top(r) - window, top(r) the best similarity of r over the map's objects
     (the reference's own best match and everything about as close: "coffee table" finds
     `table`, "bedside table" finds `nightstand` and also `table`; the size gate and the
     registration tell them apart), or s(r, o) >= strong_similarity (clearly the same thing,
     however close the best match is: a caption "a wooden chair" for "chair"),
  (b) s(r, o) >= min_similarity                         (a low absolute floor: nothing unrelated)
  (c) s(r, o) >= s(r', o) + margin for every reference r' with a *different*
     label                                            (o is most like r's label)
  (d) at most `top_k` candidates per reference, by similarity (None: no limit)

Why not the paper's "2.7": a cosine lies in [-1, 1], so 2.7 is no cosine
threshold (most likely a logit or a typo). Cosine levels also differ by space:
text-text MiniLM similarities of synonyms are ~0.85, CLIP image-text
similarities of a correct label ~0.25-0.35. Test (c) (argmax with a margin) is what
transfers between spaces; (b) is a per-space floor set in the embedder config.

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

Words are a prior, not a gate (`vocab.relation`: the reference's label, else its description,
against the object's class name and captions). An object whose words name the reference's
concept ("couch" and `sofa`, "loo" and `toilet`) or one a detector confuses it with ("bedside
table" and `side table`) is a candidate whatever the embedding says, and one whose words name
another known kind (`chair` for "bed") is not, whatever the embedding says; an object with a generic
name ("object", "furniture", `otherfurniture`, none) is of *unknown* kind, a candidate judged on
geometry alone (with the stricter rules of `verify.py` for pairs without words); every other object of
compatible size is held in *reserve*: the stage tries the best `reserve_k` of them (by how
well their size fits) for a reference no candidate explained. A reference whose own words name
no kind the vocabulary knows (`Matcher.unnamed`) has nothing to speak against an object, so it
is matched as in geometry-only mode: objects the embedding does not pick are *unknown*, not in
reserve. Each candidate carries its
`prior` ("words", "text", "related", "unknown", "reserve"), and the candidates of a reference
are ranked by it, then by similarity, then by size.

Groups (`group_max` > 1): real segmentation cuts one object into pieces. Adjacent map objects
(within `group_gap`) whose names agree with the reference, or say nothing, form a *group
candidate* when their union fits the reference's size better than any of its pieces; the
stage registers the reference on the union, and a group placement absorbs its pieces.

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
from .geometry import pca_extents, plane_basis

log = logging.getLogger(__name__)

FEATURE_MODES = ("auto", "clip", "text", "none")


#: a group must fit the reference's size this much better than its best piece (size_fit units:
#: 0.1 is a union some 10 % closer to the reference's extents)
GROUP_GAIN = 0.1

PRIORS = ("words", "text", "related", "unknown", "reserve")     # best first
STRICT_PRIORS = frozenset({"unknown", "reserve"})               # no words for it: geometry alone decides


@dataclass
class Candidate:
    ref_index: int
    object_index: int
    similarity: float
    rule: str
    oversize: bool = False     # larger than the reference: judged on the part the model explains (split)
    prior: str = "text"        # what the words say (PRIORS); unknown and reserve pairs are judged strictly
    size_fit: float = 0.0      # how far the extents are from the reference's (0: equal; log ratios)
    members: tuple[int, ...] = ()   # a group candidate: the map objects it joins (object_index is virtual)

    @property
    def strict(self) -> bool:
        return self.prior in STRICT_PRIORS


@dataclass
class Group:
    """Adjacent map objects registered as one (`index` is virtual: after the map's objects)."""

    index: int
    members: tuple[int, ...]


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
    reserve: list[Candidate] = field(default_factory=list)   # tried only for references nothing else explains
    groups: list[Group] = field(default_factory=list)


class Matcher:
    def __init__(self, feature: str = "auto", min_similarity: float = 0.35, clip_min_similarity: float = 0.2,
                 window: float = 0.1, clip_window: float = 0.03, strong_similarity: float = 0.75,
                 margin: float = 0.02, top_k: int | None = None, use_captions: bool = True,
                 map_feature_space: str = "open_clip:ViT-H-14:laion2b_s32b_b79k",
                 size_tolerance: float = 0.25, size_abs_tolerance: float = 0.05,
                 min_extent_ratio: float = 0.2, min_points: int = 30, split_max_ratio: float = 2.0,
                 words: bool = True, reserve_k: int = 4, group_max: int = 3, group_gap: float = 0.25,
                 groups_per_ref: int = 6, unknown_k: int = 4, geometry_k: int = 8):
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
        if reserve_k < 0 or group_max < 1 or group_gap < 0 or groups_per_ref < 0 or unknown_k < 1 or geometry_k < 1:
            raise ValueError("matcher needs reserve_k >= 0, group_max >= 1, group_gap >= 0, groups_per_ref >= 0, "
                             "unknown_k >= 1 and geometry_k >= 1")
        self.unknown_k = int(unknown_k)       # with words: objects no words name, per reference
        self.geometry_k = int(geometry_k)     # geometry only (no words at all): objects per reference
        self.words = bool(words)
        self.reserve_k = int(reserve_k)
        self.group_max = int(group_max)
        self.group_gap = float(group_gap)
        self.groups_per_ref = int(groups_per_ref)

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
            i = int(np.argmax(ext - limit))                 # the principal extent most over its limit
            return (f"larger than the reference: its {('largest', 'middle', 'smallest')[i]} extent "
                    f"{ext[i]:.3f} m > {limit[i]:.3f} m allowed (extents {np.round(ext, 2).tolist()} m, "
                    f"allowed {np.round(limit, 2).tolist()} m)")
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

    def size_fit(self, ext: np.ndarray, ref_ext: np.ndarray) -> float:
        """Sum over the sorted extents of |log| of their ratios (with 5 cm added to both: thin
        parts): 0 for a segment of the reference's size, larger the further it is from it."""
        a = 0.05
        return float(np.abs(np.log((np.asarray(ext) + a) / (np.asarray(ref_ext) + a))).sum())

    def _texts(self, o) -> list[str]:
        texts = [o.class_name] if o.class_name else []
        if self.use_captions:
            texts += list(o.captions[:5])
        return texts

    def word_relation(self, ref, o) -> str:
        """What the words say about (reference, object): the best relation of the reference's
        label (else its description) to the object's class name and captions (`vocab.relation`)."""
        from .vocab import relation

        texts = [t for t in self._texts(o) if str(t).strip()]
        if not texts:
            return "unknown"
        order = ("same", "related", "open", "different", "unknown")   # a generic text says least

        def best(label: str) -> str:
            return min((relation(label, t) for t in texts), key=order.index)

        rel = best(ref.label)
        if rel == "open" and str(ref.description or "").strip():
            rel_desc = best(ref.description)
            rel = rel_desc if rel_desc != "open" else rel
        return rel

    def unnamed(self, refs, rule: str) -> frozenset[int]:
        """The references whose label and description name no kind of object the vocabulary
        knows ("carver", "lounge", "hutch": a regional or trade word it lacks). Their words
        cannot speak against any object, so they are matched as in geometry-only mode: an object
        the embedding does not pick is of unknown kind (judged on geometry, by the strict rules,
        `geometry_k` of them by size, groups of pieces included), not held in reserve as if
        its name were another kind's."""
        from .vocab import concepts_of

        if rule == "none" or not self.words:
            return frozenset()
        return frozenset(i for i, r in enumerate(refs)
                         if not concepts_of(r.label) and not concepts_of(str(r.description or "")))

    def off_floor(self, points: np.ndarray, floor) -> np.ndarray:
        """A segment without the floor it bled into (`floor`: `context.Floor`, or None): its
        points within the floor band *outside* the footprint of the rest (grown by 5 cm). A real
        mask that took a patch of floor along is sized by the object, not by the patch; a
        chair's feet, inside its own footprint (a box along its principal axes), stay. The points themselves when nothing bled."""
        if floor is None or len(points) < 3:
            return points
        pts = np.asarray(points, dtype=np.float64)
        low = pts @ floor.up - floor.height <= 0.03 + 3.0 * floor.noise
        if not low.any() or (~low).sum() < max(self.min_points, 3):
            return points
        uv = pts @ np.stack(plane_basis(floor.up), axis=1)
        above = uv[~low]
        axes = np.linalg.svd(above - above.mean(axis=0), full_matrices=False)[2]   # the footprint's own axes
        uv = uv @ axes.T
        lo, hi = (above @ axes.T).min(axis=0) - 0.05, (above @ axes.T).max(axis=0) + 0.05
        outside = low & ~np.all((uv >= lo) & (uv <= hi), axis=1)
        return points[~outside] if outside.any() else points

    def match(self, objects, refs, embedder, ground=None, only=None) -> MatchResult:
        """Candidates, reserve and groups of every reference. `ground` (the map's floor, or None):
        segments are sized without their points on the floor. `only` (object indices, or None
        for all): the objects that may be candidates; the others are neither candidates nor
        ranked against them."""
        sims, rule = self.similarities(objects, refs, embedder)
        floor = self.clip_min_similarity if rule == "clip" else self.min_similarity
        window = self.clip_window if rule == "clip" else self.window
        labels = np.array([r.label.strip().lower() for r in refs])
        ref_ext = [pca_extents(r.points) for r in refs]
        result = MatchResult(rule=rule, similarity=sims)
        eligible = [j for j, o in enumerate(objects) if o.usable and not o.is_background
                    and (only is None or j in only)]
        shape = {j: self.off_floor(objects[j].points, ground) for j in eligible}
        obj_ext = {j: pca_extents(shape[j]) if len(shape[j]) >= 3 else np.zeros(3) for j in eligible}
        # a segment that bled into the floor is judged like an oversize one: on the part the
        # model claims, its floor points left to the floor
        bled = {j: self.split_max_ratio > 0 and len(objects[j].points) - len(shape[j]) >= self.min_points
                for j in eligible}
        relations: dict[tuple[int, int], str] = {}
        unnamed = self.unnamed(refs, rule)
        for i, ref in enumerate(refs):
            other = labels != labels[i]
            top = max((float(sims[i, j]) for j in eligible), default=-1.0)
            passing, reserve = [], []
            for j in eligible:
                o = objects[j]
                s = float(sims[i, j])
                prior, why_not = "unknown", ""
                if rule != "none":
                    rel = self.word_relation(ref, o) if self.words else "open"
                    if rule == "clip" and o.clip_ft is not None and rel == "unknown":
                        rel = "open"                       # its image features say what it is
                    relations[(i, j)] = rel
                    if s < floor:
                        why_not = f"similarity {s:.2f} < {floor:.2f}"
                    elif s < top - window and (rule == "clip" or s < self.strong_similarity):
                        why_not = f"ranks below the reference's best match (sim {top:.2f} - window {window:.2f})"
                    else:
                        rival = float(sims[other, j].max()) if other.any() else -1.0
                        if s < rival + self.margin:
                            why_not = f"closer to another reference label (sim {rival:.2f})"
                    if rule == "clip" and o.clip_ft is not None:
                        prior = "reserve" if why_not else "text"   # features, not names, decide
                    elif rel == "same":
                        prior = "words"
                    elif rel == "unknown":
                        prior = "unknown"
                    elif rel == "different":
                        prior = "reserve"                  # two known kinds: the words speak against it
                        why_not = why_not or "the words name another kind of object"
                    elif not why_not:
                        prior = "text"
                    elif rel == "related":
                        prior = "related"
                    elif i in unnamed:
                        prior = "unknown"                  # words the vocabulary lacks speak against nothing
                    else:
                        prior = "reserve"
                size_why = self.size_check(shape[j], ref_ext[i])
                oversize = bool(size_why.startswith("larger") and self.oversize_ok(shape[j], ref_ext[i]))
                oversize |= bool(not size_why and bled[j])
                cand = Candidate(i, j, s, rule, oversize=oversize, prior=prior,
                                 size_fit=self.size_fit(obj_ext[j], ref_ext[i]))
                if prior == "reserve":
                    if not size_why or oversize:
                        reserve.append(cand)
                    result.rejected.append(Rejection(i, j, s, why_not or "the words name another kind of object"))
                    continue
                if size_why and not oversize:
                    result.rejected.append(Rejection(i, j, s, size_why))
                    continue
                passing.append(cand)
            # objects no words name: the `unknown_k` best-sized ones (a map of many "object"s does
            # not register every reference against every object); in geometry-only mode, where
            # every object is one, the `geometry_k` best-sized, and so for a reference whose own
            # words name no kind the vocabulary knows (it is in geometry-only mode)
            k = self.geometry_k if rule == "none" or i in unnamed else self.unknown_k
            unknown = sorted((c for c in passing if c.prior == "unknown"), key=lambda c: (c.size_fit, c.object_index))
            for c in unknown[k:]:
                result.rejected.append(Rejection(i, c.object_index, c.similarity,
                                                 f"no words name it, and {k} objects fit the "
                                                 "reference's size better"))
            dropped = {c.object_index for c in unknown[k:]}
            passing = [c for c in passing if c.object_index not in dropped]
            passing.sort(key=lambda c: (PRIORS.index(c.prior), -c.similarity, c.size_fit, c.object_index))
            if self.top_k is not None:
                for c in passing[self.top_k:]:
                    result.rejected.append(Rejection(i, c.object_index, c.similarity, f"beyond top_k={self.top_k}"))
                passing = passing[: self.top_k]
            result.candidates.extend(passing)
            reserve.sort(key=lambda c: (c.oversize, c.size_fit, -c.similarity, c.object_index))
            result.reserve.extend(reserve[: self.reserve_k])
        if self.group_max > 1 and self.groups_per_ref > 0:
            self._add_groups(result, objects, refs, eligible, obj_ext, ref_ext, relations, shape, unnamed)
        log.info("candidate matching by %s: %d candidate pair(s), %d in reserve, %d group(s)", rule,
                 len(result.candidates), len(result.reserve), len(result.groups))
        return result

    # -- groups: one object in pieces --------------------------------------------------------
    def adjacency(self, objects, eligible: list[int]) -> dict[int, set[int]]:
        """Eligible objects within `group_gap` of each other (nearest points)."""
        from scipy.spatial import cKDTree

        pts = {j: np.asarray(objects[j].points, dtype=np.float64) for j in eligible if len(objects[j].points) >= 3}
        keys = sorted(pts)
        lo = {j: pts[j].min(axis=0) for j in keys}
        hi = {j: pts[j].max(axis=0) for j in keys}
        trees: dict[int, cKDTree] = {}
        adj: dict[int, set[int]] = {j: set() for j in keys}
        for a_i, a in enumerate(keys):
            for b in keys[a_i + 1:]:
                if np.any(lo[a] > hi[b] + self.group_gap) or np.any(lo[b] > hi[a] + self.group_gap):
                    continue
                if b not in trees:
                    trees[b] = cKDTree(pts[b])
                d, _ = trees[b].query(pts[a], k=1, distance_upper_bound=self.group_gap)
                if np.isfinite(d).any():
                    adj[a].add(b)
                    adj[b].add(a)
        return adj

    def _add_groups(self, result: MatchResult, objects, refs, eligible, obj_ext, ref_ext, relations,
                    shape, unnamed: frozenset = frozenset()) -> None:
        adj = self.adjacency(objects, eligible)
        # connected sets of 2..group_max objects, each listed once (sorted members)
        sets: set[tuple[int, ...]] = set()
        frontier = [(j,) for j in sorted(adj)]
        for _ in range(self.group_max - 1):
            grown = set()
            for g in frontier:
                for m in g:
                    for n in adj[m]:
                        if n not in g:
                            grown.add(tuple(sorted((*g, n))))
            sets |= grown
            frontier = sorted(grown)
        if not sets:
            return
        ok_words = {"text", "words", "related", "unknown"}
        per_ref: dict[int, list[tuple[float, tuple[int, ...]]]] = {}
        cand_pairs = {(c.ref_index, c.object_index) for c in result.candidates}
        ext_cache: dict[tuple[int, ...], np.ndarray] = {}
        # the references whose words decide which pieces may join (else geometry alone: any may)
        by_words = {i for i in range(len(refs)) if result.rule != "none" and i not in unnamed}
        for i, ref in enumerate(refs):
            for g in sorted(sets):
                if i in by_words and not all(
                        (i, m) in cand_pairs or relations.get((i, m)) in ("same", "related", "unknown")
                        for m in g):
                    continue
                if g not in ext_cache:
                    ext_cache[g] = pca_extents(np.concatenate([shape[m] for m in g]))
                ext = ext_cache[g]
                limit = ref_ext[i] * (1 + self.size_tolerance) + self.size_abs_tolerance
                if np.any(ext > limit):
                    continue
                fit = self.size_fit(ext, ref_ext[i])
                if fit > min(self.size_fit(obj_ext[m], ref_ext[i]) for m in g) - GROUP_GAIN:
                    continue            # a piece alone fits the reference about as well: no reason to join
                per_ref.setdefault(i, []).append((fit, g))
        index = {}
        base = len(objects)
        prior_of = {(c.ref_index, c.object_index): c.prior for c in result.candidates}
        for i in sorted(per_ref):
            for fit, g in sorted(per_ref[i])[: self.groups_per_ref]:
                if g not in index:
                    index[g] = base + len(result.groups)
                    result.groups.append(Group(index[g], g))
                priors = [prior_of.get((i, m), "unknown") for m in g]
                prior = min(priors, key=PRIORS.index) if i in by_words else "unknown"
                if prior not in ok_words:
                    prior = "unknown"
                sim = max(float(result.similarity[i, m]) for m in g)
                result.candidates.append(Candidate(i, index[g], sim, result.rule, prior=prior, size_fit=fit,
                                                   members=g))
