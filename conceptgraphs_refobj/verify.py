"""Is a placement plausible, is it the only good one, and which of two is the better explanation?

The measures (all on the shared `Scorer`'s scale, see `registration/base.py`):

* **quality** Q in [0, 1]: the mean over *observed* points of ``max(0, 1 - (e / tau)^2)``,
  e the distance to the placed model's surface, tau the *loose* tolerance
  (`Tolerances.loose`, 5 % of the reference's size, never below the fitness distance).
  An exact model scores near 1 at sensor noise; a catalogue look-alike 2-5 cm off the real
  surface still scores 0.6-0.8; a wrong pose leaves whole parts of the observation
  unexplained. Q ranks hypotheses, references and objects.
* **fitness** (the inlier fraction at the tight distance) and **coverage** are reported as
  before; coverage guards against a small fragment "explained" by a large model.

Adaptive acceptance (`acceptance=adaptive`, `Adaptive`, the default). The rules are numbered here and only here;
the README, docs/ARCHITECTURE.md and the code cite these numbers (`tests/test_docs.py` checks
that every citation names a rule of this list). A hypothesis is *plausible* when

1. Q >= `min_quality` (most of the observation is explained at the loose tolerance),
2. coverage >= `min_coverage`,
3. it is **supported** (when the map has a floor and the reference is `supported`): the lowest
   band of the model rests on a horizontal surface of another object or on the fitted floor
   plane: furniture turned on its side or upside down floats above the floor or sinks into it;
   an upright model (declared `up`, within `max_tilt`) whose base lies where the base of its
   observation lies (`base_height_gap` within `PairJudge.support_distance`) is supported as well as
   what was seen: real scans miss thin legs, in a reference and in a map alike; not so a
   *reserve* pair (the words name another kind of object): its model must rest on a surface
   (a cabinet model on a television on the wall floats, however well it fits). A reference of
   a mounted kind (`vocab.MOUNTED_CONCEPTS`: a sink hangs in its counter or on the wall) on an
   object the words name as that kind is not held to this rule (`stage.search._judge`),
4. it sinks no more than `max_below_floor` of its points under the floor, and, when the
   reference declares its `up` axis, it stands within `max_tilt` degrees of upright,
5. it collides with other solid objects on no more than `collision_max` of its points,
6. with camera views, no more than `free_space_max` of it lies where a camera saw through,
7. pairs without words for them (an object with a generic name, a reserve candidate, every
   pair in geometry-only mode; `strict`): coverage >= `strict_min_coverage`, and (maps with a
   floor) the observation spans at least `strict_min_extent` of the placed model along the
   model's largest horizontal axis: a large model does not claim a small object whose extent
   it cannot account for; a *reserve* pair (the words name another kind) reaches coverage >=
   `reserve_min_coverage`,
8. on a segment larger than the reference (`split`, see `stage/repair.py`): Q is measured on the
   observed points inside the placed model's box (grown by the loose tolerance); they must be at
   least `split_min_claim` of the segment, and at most `split_attached_max` of the rest may be
   connected to that part while on neither the floor nor another map object (fewer than
   `split_min_rest` such points are noise at the edge of the model's box, as a rest that small
   is no new object), unless that rest touches the claimed part along a narrow contact (at most
   `split_contact_max` of the claimed points lie within the connection radius of it): a
   neighbour fused into the segment (two chairs side by side) meets the object at a contact, a
   pose shifted along the object or a small model on a part of a larger one leaves the object's
   own other part attached along a whole cross-section. A separable rest becomes its own object
   (`stage/repair.py`). A pair's hypotheses on such a segment rank by the share of the segment
   they explain, Q x the claimed share (`strategy.explained`), so that no pose wins by claiming
   less of it (the contact of a large flat object's own cross-section is a small share of it).

It is *accepted* when, in addition (stage level, `RefineStage`):

9. it is **unique**: every plausible hypothesis with a *different* placed shape (more than 15 %
   of either placed model farther than tau from the other: a symmetric model turned onto
   itself is the same shape) leaves clearly more unexplained:
   ``1 - Q_rival >= ambiguity_ratio * (1 - Q) + ambiguity_margin``; so does one just under
   `min_quality` (within 2x `ambiguity_margin` of Q) that passes every other rule (near the
   bar, 0.51 against 0.49 says nothing); on an oversize segment (rule 8) each quality is
   measured on the part its pose claims, so a rival that claims less of the segment than the
   best pose counts as explaining ``Q_rival x claimed_rival / claimed_best`` (what it leaves
   unclaimed, the best pose explains),
10. it is as good as this reference gets: ``1 - Q <= max(exact_ratio * (1 - Q_best), exact_floor)``
   where Q_best is the reference's best plausible quality in the map (a group and its own single
   pieces are one candidate, never measured against each other; a pair that covers at least
   `whole_cover` of its model, seen nearly whole, is measured only against pairs covering at least
   `best_min_cover` of its coverage: a patch a third of the model's size, a cabinet's side panel,
   is explained better by many models than a whole object with clutter on it), or the quality of a pose
   that passed every rule but the cameras' free space (rule 6: the views say the model is not
   there as placed, not that an object it explains far worse is the reference's). An exact
   reference that explains its own instance at noise level does not also sit on a look-alike
   that leaves a structure unexplained; a catalogue model that is approximate everywhere is
   judged by the other rules alone,
11. it matches the reference's colours about as well as any other credible object does (when
   the reference and the map both carry colours): where the placed model meets the observed
   surface, the per-channel gain-normalised colour difference (`colour_disagreement`) must not
   exceed `colour_ratio` times (and `colour_margin` more than) that of another object this
   reference explains credibly (plausible, or refused only as part of a larger segment) and
   covers at least half as much of the model as this placement does (a colour match on a
   small patch is weak evidence): a
   reference scanned once is that physical object, and a look-alike chair of another fabric a
   metre away is not it, however well its shape fits,
12. it wins the assignment: no better explanation holds the object, and it does not
   duplicate a better placement (a fragment of an object already completed); the assignment's
   weight is quality x explained points x height fit (the placed model's top against the
   observation's), and of references that are one shape at two sizes, a size is refused where
   the other stands `twin_margin` closer to the observed height (top and floor: one mesh at two
   scales goes where its height fits, `stage/assign.py: scale_fits`); a copy (a second object
   of a placed reference) explains its object about as well as the placement
   (`copy_ratio`), with at least half its coverage, and is no piece next to it; a reference
   that explains its best object less than `copy_min_quality` is a look-alike of it, and a
   look-alike has no copies; and no placement keeps an object that another reference explains
   clearly better (`ambiguity_ratio` x less unexplained) on the same map objects: one placed
   nowhere, or one placed elsewhere whose copy the object would be.

`acceptance=threshold` (`PaperThreshold`) is the paper's rule: fitness >= `fitness_threshold` and
coverage >= `min_coverage`, with the collision check; nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .geometry import axis_angle, rotation_between, transform_points
from .registration.base import Score, Tolerances


class AcceptancePolicy:
    """One rule set: its bars, and the answers to the questions the strategy and the stage ask
    (each names a step the paper's rule leaves out). Chosen by config: the `acceptance` node's
    `_target_` (conf/acceptance/: `adaptive`, `threshold`), built in `config.build_verifier`."""

    name = ""
    fitness_gate = False      # a hypothesis passes on the fitness bar alone (else rules 1-8)
    rank_by_fitness = False   # hypotheses ranked by fitness (else by quality)
    first_look = False        # one registration at every pair before the full schedule
    groups = False            # group candidates and the reserve (else the words gate, one object each)
    split = False             # an oversize segment judged on its claimed part (else the size gate)
    free_space = False        # the frames' free space is checked (views are loaded)
    alternates = False        # the turned rivals are measured
    ambiguity = False         # rule 9: unique
    beyond_best = False       # rule 10: as good as this reference gets
    colour = False            # rule 11: as good in colour as this reference gets
    judged_copies = False     # rule 12's copies: explained about as well as the placement

    def __init__(self, min_coverage: float, fitness_threshold: float | None = None):
        if not 0.0 <= float(min_coverage) <= 1.0:
            raise ValueError(f"acceptance.min_coverage must be in [0, 1], got {min_coverage}")
        if fitness_threshold is not None and not 0.0 < float(fitness_threshold) <= 1.0:
            raise ValueError(f"acceptance.fitness_threshold must be in (0, 1], got {fitness_threshold}")
        self.min_coverage = float(min_coverage)                 # rule 2 (and the paper's coverage bar)
        self.fitness_threshold = None if fitness_threshold is None else float(fitness_threshold)

    def __repr__(self) -> str:
        bars = f"min_coverage={self.min_coverage}"
        if self.fitness_threshold is not None:
            bars = f"fitness_threshold={self.fitness_threshold}, " + bars
        return f"{type(self).__name__}({bars})"


class Adaptive(AcceptancePolicy):
    """Our rules (`acceptance=adaptive`, the default): rules 1-12 above, their settings in the
    `verify` node."""

    name = "adaptive"
    first_look = groups = split = free_space = alternates = ambiguity = beyond_best = colour = judged_copies = True

    def __init__(self, min_coverage: float = 0.15):
        super().__init__(min_coverage)


class PaperThreshold(AcceptancePolicy):
    """The paper's rule (`acceptance=threshold`): fitness >= `fitness_threshold` and coverage
    >= `min_coverage`, with the collision check; none of the other rules. (The stage's size gate
    and assignment, one reference per object and pieces of a placed object not taken for
    copies, apply under either rule set.)"""

    name = "threshold"
    fitness_gate = rank_by_fitness = True

    def __init__(self, fitness_threshold: float = 0.7, min_coverage: float = 0.0):
        super().__init__(min_coverage, fitness_threshold)


POLICIES = {"adaptive": Adaptive, "threshold": PaperThreshold}
MODES = tuple(POLICIES)


def acceptance_policy(mode) -> AcceptancePolicy:
    """A policy object, or the default policy of a rule set's name (`MODES`)."""
    if isinstance(mode, AcceptancePolicy):
        return mode
    if mode not in POLICIES:
        raise ValueError(f"the acceptance rule set must be one of {MODES} (or a policy object), got '{mode}'")
    return POLICIES[mode]()


@dataclass(frozen=True)
class Evidence:
    """Everything measured about one hypothesis (None: not measurable here)."""

    score: Score
    support: float | None = None
    below_floor: float | None = None
    collision: float = 0.0
    colliders: tuple[int, ...] = ()
    free_space: float | None = None
    tilt: float | None = None          # degrees between the model's declared up and the map's
    claimed: float | None = None       # split (oversize segment): share of its points in the model's box
    attached: float | None = None      # ... share of the rest attached to the claimed part
    extent: float | None = None        # strict pairs: observed span / placed model's width (`width_share`)
    base_gap: float | None = None      # unsupported upright models: base height above the observation's base (m)
    contact: float | None = None       # split: share of the claimed points touching the attached rest

    def record(self) -> dict:
        out = {"quality": round(self.score.quality, 4), "coverage": round(self.score.coverage, 4),
               "median_residual": None if not np.isfinite(self.score.median) else round(self.score.median, 4),
               "collision": round(self.collision, 4)}
        for k in ("support", "below_floor", "free_space", "tilt"):
            v = getattr(self, k)
            out[k] = None if v is None else round(float(v), 4)
        for k in ("claimed", "attached", "contact", "extent", "base_gap"):
            v = getattr(self, k)
            if v is not None:
                out[k] = round(float(v), 4)
        return out

    def but(self, **kw) -> "Evidence":
        from dataclasses import replace

        return replace(self, **kw)


@dataclass(frozen=True)
class Verdict:
    evidence: Evidence
    passed: bool
    reason: str = ""


class Verifier:
    """The acceptance settings (config node `verify`); `judge()` binds them to one pair."""

    def __init__(self, policy: AcceptancePolicy | str = "adaptive", min_quality: float = 0.5,
                 support: bool = True, min_support: float = 0.1, max_below_floor: float = 0.05,
                 collision_max: float = 0.2, free_space_max: float = 0.05, max_tilt: float = 10.0,
                 ambiguity_ratio: float = 1.5, ambiguity_margin: float = 0.02,
                 exact_ratio: float = 3.0, exact_floor: float = 0.1, whole_cover: float = 0.8,
                 best_min_cover: float = 0.5,
                 split_min_claim: float = 0.4, split_attached_max: float = 0.1, split_min_rest: int = 30,
                 split_contact_max: float = 0.03,
                 strict_min_coverage: float = 0.4, strict_min_extent: float = 0.6, strict_exact_ratio: float = 1.5,
                 copy_ratio: float = 1.2, reserve_min_coverage: float = 0.4, copy_min_quality: float = 0.7,
                 copy_coverage: float = 0.5,
                 colour_ratio: float = 2.0, colour_margin: float = 0.1, twin_tol: float = 0.02,
                 twin_margin: float = 0.05):
        self.policy = acceptance_policy(policy)    # a policy object, or a rule set's name (MODES)
        for name, v in (("min_quality", min_quality), ("min_support", min_support),
                        ("max_below_floor", max_below_floor), ("collision_max", collision_max),
                        ("free_space_max", free_space_max), ("exact_floor", exact_floor),
                        ("whole_cover", whole_cover), ("best_min_cover", best_min_cover),
                        ("split_min_claim", split_min_claim),
                        ("split_attached_max", split_attached_max), ("split_contact_max", split_contact_max),
                        ("strict_min_coverage", strict_min_coverage),
                        ("strict_min_extent", strict_min_extent), ("copy_min_quality", copy_min_quality),
                        ("copy_coverage", copy_coverage)):
            if not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"verify.{name} must be in [0, 1], got {v}")
        if ambiguity_margin < 0 or exact_ratio < 1 or ambiguity_ratio < 1:
            raise ValueError("verify needs ambiguity_margin >= 0, ambiguity_ratio >= 1 and exact_ratio >= 1")
        self.ambiguity_ratio = float(ambiguity_ratio)
        if not 0 <= max_tilt <= 180:
            raise ValueError(f"verify.max_tilt must be in [0, 180] degrees, got {max_tilt}")
        self.max_tilt = float(max_tilt)
        self.min_quality = float(min_quality)
        self.support = bool(support)
        self.min_support = float(min_support)
        self.max_below_floor = float(max_below_floor)
        self.collision_max = float(collision_max)
        self.free_space_max = float(free_space_max)
        self.ambiguity_margin = float(ambiguity_margin)
        self.exact_ratio = float(exact_ratio)
        self.exact_floor = float(exact_floor)
        self.whole_cover = float(whole_cover)
        self.best_min_cover = float(best_min_cover)
        self.split_min_claim = float(split_min_claim)
        self.split_attached_max = float(split_attached_max)
        self.split_contact_max = float(split_contact_max)
        if split_min_rest < 0:
            raise ValueError(f"verify.split_min_rest must be >= 0, got {split_min_rest}")
        self.split_min_rest = int(split_min_rest)
        if strict_exact_ratio < 1:
            raise ValueError(f"verify.strict_exact_ratio must be >= 1, got {strict_exact_ratio}")
        self.strict_min_coverage = float(strict_min_coverage)
        self.strict_min_extent = float(strict_min_extent)
        self.strict_exact_ratio = float(strict_exact_ratio)
        if copy_ratio < 1:
            raise ValueError(f"verify.copy_ratio must be >= 1, got {copy_ratio}")
        self.copy_ratio = float(copy_ratio)
        self.copy_min_quality = float(copy_min_quality)
        self.copy_coverage = float(copy_coverage)
        if not 0.0 <= float(reserve_min_coverage) <= 1.0:
            raise ValueError(f"verify.reserve_min_coverage must be in [0, 1], got {reserve_min_coverage}")
        self.reserve_min_coverage = float(reserve_min_coverage)
        if colour_ratio != 0 and colour_ratio < 1 or colour_margin < 0:
            raise ValueError(f"verify.colour_ratio must be 0 (off) or >= 1 and verify.colour_margin >= 0, got "
                             f"{colour_ratio} and {colour_margin}")
        self.colour_ratio = float(colour_ratio)
        self.colour_margin = float(colour_margin)
        if twin_tol < 0 or twin_margin < 0:
            raise ValueError(f"verify.twin_tol and verify.twin_margin must be >= 0 (0: off), got {twin_tol} "
                             f"and {twin_margin}")
        self.twin_tol = float(twin_tol)
        self.twin_margin = float(twin_margin)

    @property
    def min_coverage(self) -> float:
        """Rule 2's bar: the policy's."""
        return self.policy.min_coverage

    @property
    def fitness_threshold(self) -> float | None:
        """The paper's fitness bar (None under our rules): the policy's."""
        return self.policy.fitness_threshold

    def continues(self, ev: "Evidence") -> bool:
        """Rule 8's separability: the rest of an oversize segment continues the claimed part
        (attached to it, along a wide contact), so the pose is not on a separable part."""
        return (ev.attached is not None and ev.attached > self.split_attached_max
                and (ev.contact is None or ev.contact > self.split_contact_max))

    def seen_empty(self, ev: "Evidence") -> bool:
        """Rule 6: more than `free_space_max` of the placed model lies where a camera saw through
        (never without views: `free_space` is measured only for a pose that passes every other rule)."""
        return ev.free_space is not None and ev.free_space > self.free_space_max

    def judge(self, scorer, reference: np.ndarray, observed: np.ndarray, context=None, own_index: int = -1,
              exempt: set[int] | None = None, supported: bool = True, up=None, split: bool = False,
              strict: bool = False, members: tuple[int, ...] = (), reserve: bool = False,
              map_up=None) -> "PairJudge":
        """`up`: the reference's declared up axis (model frame), or None. `split`: the observed
        segment is larger than the reference and is judged on the part the model explains.
        `strict`: no words for this pair (rule 7). `members`: a group candidate's map objects
        (its own points for support and collisions). `map_up`: the map's up axis for a pair
        judged without a `context` (a lone pair whose vertical is known); with a context, its
        floor's."""
        own = set(members) | {own_index}
        return PairJudge(self, scorer, reference, observed, context, own_index,
                         set(exempt or ()) | own, supported, up, split, strict or reserve, frozenset(own), reserve,
                         map_up)

    # -- stage-level rules ----------------------------------------------------------------
    def ambiguous(self, best: Evidence, rival: Evidence | None) -> bool:
        """Rule 9: the rival leaves less than `ambiguity_ratio` times the best's unexplained
        share (plus `ambiguity_margin`) unexplained. An exact model that explains 99 % of a view
        is clearly better than a flip that explains 94 %; a look-alike at 70 % is not clearly
        better than a flip at 66 %. On an oversize segment, a rival that claims less than the
        best pose is charged for the part it leaves unclaimed."""
        if rival is None:
            return False
        u_best, u_rival = 1.0 - best.score.quality, 1.0 - rival.score.quality
        if best.claimed is not None and rival.claimed is not None and rival.claimed < best.claimed:
            # an oversize segment: the rival leaves unclaimed a part the best pose explains
            u_rival = 1.0 - rival.score.quality * rival.claimed / best.claimed
        return u_rival < self.ambiguity_ratio * u_best + self.ambiguity_margin

    def poor_copy(self, quality: float, placed_quality: float) -> bool:
        """Rule 12's copies: a second object of a reference must be explained about as well as
        the placement it copies: ``1 - Q <= max(copy_ratio * (1 - Q_placed) + ambiguity_margin,
        exact_floor)`` (identical furniture does, seen from another side; a neighbour of the same
        kind leaves more unexplained)."""
        return (1.0 - quality) > max(self.copy_ratio * (1.0 - placed_quality) + self.ambiguity_margin,
                                     self.exact_floor)

    def colour_beyond_best(self, disagreement: float, best: float) -> bool:
        """Rule 11: this pair's colours differ from the reference's far more than another
        credible pair's do (``D > colour_ratio * D_best`` and ``D - D_best > colour_margin``)."""
        return (self.colour_ratio > 0 and disagreement > self.colour_ratio * best
                and disagreement - best > self.colour_margin)

    def beyond_best(self, quality: float, best_quality: float, strict: bool = False) -> bool:
        """Rule 10: this pair leaves far more unexplained than the reference's best pair. A pair
        without words (`strict`) must explain its object about as well as the best:
        ``1 - Q <= strict_exact_ratio * (1 - Q_best) + ambiguity_margin``."""
        if strict:
            return (1.0 - quality) > self.strict_exact_ratio * (1.0 - best_quality) + self.ambiguity_margin
        return (1.0 - quality) > max(self.exact_ratio * (1.0 - best_quality), self.exact_floor)


class PairJudge:
    """Verdicts for hypotheses of one (reference, observed object) pair."""

    def __init__(self, verifier: Verifier, scorer, reference, observed, context, own_index, exempt, supported,
                 ref_up=None, split: bool = False, strict: bool = False, own: frozenset = frozenset(),
                 reserve: bool = False, map_up=None):
        self.v = verifier
        self.map_up = None if map_up is None else np.asarray(map_up, dtype=np.float64) / np.linalg.norm(map_up)
        self.ref_up = None if ref_up is None else np.asarray(ref_up, dtype=np.float64) / np.linalg.norm(ref_up)
        self.scorer = scorer
        self.reference = reference
        self.observed = observed
        self.context = context
        self.own_index = own_index
        self.own = frozenset(own) or frozenset({own_index})
        self.strict = bool(strict)
        self.reserve = bool(reserve)
        self.exempt = exempt
        self.supported = supported
        self.tol: Tolerances = scorer.threshold(reference, observed)
        self.sample = scorer.model_sample(reference)        # <= coverage_points model points
        self.extent = scorer.model_extent(reference)
        self.split = bool(split)
        self._graph = None          # split: (points elsewhere, components), built once per pair
        if self.split:
            ref = np.asarray(reference, dtype=np.float64)
            margin = self.tol.loose
            self._box = (ref.min(axis=0) - margin, ref.max(axis=0) + margin)

    @property
    def up(self):
        """The map's up axis: its floor's (`context`), else the one given (`map_up`), else None."""
        return self.map_up if self.context is None else self.context.up

    def placed(self, T: np.ndarray) -> np.ndarray:
        return transform_points(np.asarray(T, dtype=np.float64), self.sample)

    # -- split: an oversize segment judged on the part the model explains -------------------
    def claimed_mask(self, T: np.ndarray) -> np.ndarray:
        """Observed points inside the placed model's box (its bounding box in the model frame,
        grown by the loose tolerance): the part this placement claims; all points without split."""
        if not self.split:
            return np.ones(len(self.observed), bool)
        T = np.asarray(T, dtype=np.float64)
        local = (self.observed - T[:3, 3]) @ T[:3, :3]
        lo, hi = self._box
        return np.all((local >= lo) & (local <= hi), axis=1)

    def attached_share(self, claimed: np.ndarray) -> tuple[float, float]:
        """(share of the unclaimed points that are *attached* to the claimed part: connected to
        it by a radius graph at a few point spacings, and neither on the floor nor on another
        map object; share of the claimed points that touch them: the *contact*). A correct pose
        leaves a rest that is something else (floor, a neighbour, a separate cluster: ~0); a
        pose shifted off the object, or a small model on a part of a larger one, leaves the
        object's own other part attached along a whole cross-section of it (a wide contact); a
        neighbour fused into the segment touches the claimed part along a narrow contact only
        (two chairs side by side, a chair against a table)."""
        rest = ~claimed
        if not rest.any():
            return 0.0, 0.0
        other, comp = self._rest_graph()
        touching = np.zeros(comp.max() + 1, bool)
        touching[np.unique(comp[claimed & ~other])] = True
        attached = rest & ~other & touching[comp]
        if attached.sum() < self.v.split_min_rest:
            return 0.0, 0.0         # a few points at the edge of the model's box: noise, not a part
        inside = claimed & ~other
        contact = contact_share(self.observed[attached], self.observed[inside], self._graph_radius())
        return float(attached.sum() / rest.sum()), contact

    def _graph_radius(self) -> float:
        return connection_radius(self.context.voxel if self.context is not None else 0.0, self.tol)

    def _rest_graph(self) -> tuple[np.ndarray, np.ndarray]:
        """(points on the floor or on another object, connected components of the others):
        independent of the pose, so computed once per pair."""
        if self._graph is None:
            pts = self.observed
            voxel = self.context.voxel if self.context is not None else 0.0
            other = np.zeros(len(pts), bool)
            if self.context is not None:
                other = self.context.elsewhere(pts, self.own_index, max(2.0 * voxel, self.tol.fit))
            self._graph = (other, components(pts, self._graph_radius(), keep=~other))
        return self._graph

    def evidence(self, T: np.ndarray, score: Score | None = None) -> Evidence:
        claimed_share = attached = contact = None
        if self.split:
            mask = self.claimed_mask(T)
            claimed_share = float(mask.mean())
            sub = self.observed[mask] if mask.sum() >= 10 else self.observed
            score = score or self.scorer.score(self.reference, sub, T, threshold=self.tol)
            attached, contact = self.attached_share(mask)
        score = score or self.scorer.score(self.reference, self.observed, T, threshold=self.tol)
        ctx = self.context
        if ctx is None:
            return Evidence(score, claimed=claimed_share, attached=attached, contact=contact)
        placed = self.placed(T)
        reach = self.support_distance()
        band = max(2.0 * ctx.voxel, 0.02)
        support = ctx.support(placed, self.own, reach, band) if self.supported else None
        below = ctx.below_floor(placed, self.tol.loose)
        coll, who = ctx.collisions(placed, self.exempt, self.tol.fit)
        tilt = None
        if self.ref_up is not None and ctx.up is not None:
            cos = float(np.clip((np.asarray(T)[:3, :3] @ self.ref_up) @ ctx.up, -1.0, 1.0))
            tilt = float(np.degrees(np.arccos(cos)))
        extent = width_share(placed, self.observed, ctx.up) if self.strict and ctx.up is not None else None
        base_gap = None
        if support is not None and support < self.v.min_support and tilt is not None:
            base_gap = base_height_gap(placed, self.observed, ctx.up, band)
        return Evidence(score, support, below, coll, tuple(who), None, tilt, claimed_share, attached, extent,
                        base_gap, contact)

    def support_distance(self) -> float:
        """How close (m) a model's base must come to a surface to rest on it (maps with a context)."""
        return max(self.tol.loose, 3.0 * self.context.voxel)

    def with_free_space(self, T: np.ndarray, ev: Evidence) -> Evidence:
        if self.context is None or self.context.views is None:
            return ev
        return ev.but(free_space=self.context.free_space(self.placed(T), self.tol.loose))

    def __call__(self, T: np.ndarray, score: Score | None = None, quality_bar: bool = True) -> Verdict:
        """The pose's verdict under the rules; `quality_bar=False` judges it by every rule but
        `min_quality` (is a pose just under the bar otherwise plausible: rule 9's rivals)."""
        ev = self.evidence(T, score)
        s = ev.score
        v = self.v
        if v.policy.fitness_gate:
            if s.fitness < v.fitness_threshold:
                return Verdict(ev, False, f"fitness {s.fitness:.3f} < {v.fitness_threshold:.2f}")
            if s.coverage < v.min_coverage:
                return Verdict(ev, False, f"model coverage {s.coverage:.3f} < {v.min_coverage:.2f}")
            if ev.collision > v.collision_max:
                return Verdict(ev, False, self._collision_reason(ev))
            return Verdict(ev, True)
        if quality_bar and s.quality < v.min_quality:
            return Verdict(ev, False, f"quality {s.quality:.3f} < {v.min_quality:.2f} (observation not explained)")
        if s.coverage < v.min_coverage:
            return Verdict(ev, False, f"model coverage {s.coverage:.3f} < {v.min_coverage:.2f} "
                                      "(observation too small a part)")
        if self.reserve and s.coverage < v.reserve_min_coverage:
            return Verdict(ev, False, f"model coverage {s.coverage:.3f} < {v.reserve_min_coverage:.2f}, and the "
                                      "words name another kind of object (reserve)")
        if self.strict and s.coverage < v.strict_min_coverage:
            return Verdict(ev, False, f"model coverage {s.coverage:.3f} < {v.strict_min_coverage:.2f}, and no "
                                      "words name this object (strict)")
        if ev.extent is not None and ev.extent < v.strict_min_extent:
            return Verdict(ev, False, f"the observation spans only {share(ev.extent, v.strict_min_extent)} of the "
                                      f"placed model (< {v.strict_min_extent:.0%}), and no words name this object (strict)")
        if ev.claimed is not None and ev.claimed < v.split_min_claim:
            return Verdict(ev, False, f"explains only {share(ev.claimed, v.split_min_claim)} of a segment larger "
                                      f"than the model (< {v.split_min_claim:.0%})")
        if v.continues(ev):
            return Verdict(ev, False, f"{share(ev.attached, v.split_attached_max)} of the segment outside the model "
                                      f"continues it (> {v.split_attached_max:.0%}) along "
                                      f"{share(ev.contact, v.split_contact_max)} of the claimed part "
                                      f"(> {v.split_contact_max:.0%}): not a separable part")
        if v.support and ev.support is not None and ev.support < v.min_support and (self.reserve or not (
                ev.base_gap is not None and ev.base_gap <= self.support_distance())):
            return Verdict(ev, False, f"not supported: {share(ev.support, v.min_support)} of its base rests on a surface "
                                      f"(< {v.min_support:.0%}; turned over, or floating)")
        if ev.tilt is not None and ev.tilt > v.max_tilt:
            return Verdict(ev, False, f"not upright: its up axis is {ev.tilt:.0f} deg from the map's (> {v.max_tilt:g})")
        if ev.below_floor is not None and ev.below_floor > v.max_below_floor:
            return Verdict(ev, False, f"{share(ev.below_floor, v.max_below_floor)} of the model lies under the floor")
        if ev.collision > v.collision_max:
            return Verdict(ev, False, self._collision_reason(ev))
        ev = self.with_free_space(T, ev)
        if v.seen_empty(ev):
            return Verdict(ev, False, f"{share(ev.free_space, v.free_space_max)} of the model lies in space the "
                                      "cameras saw empty")
        return Verdict(ev, True)

    def _collision_reason(self, ev: Evidence) -> str:
        who = ", ".join(str(i) for i in ev.colliders[:4])
        return (f"placed model collides with other map objects ({ev.collision:.0%} of its points, "
                f"> {self.v.collision_max:.0%}; objects {who})")

    # -- comparing hypotheses -------------------------------------------------------------
    def shape_distance(self, T_a: np.ndarray, T_b: np.ndarray) -> float:
        """Mean distance from the model placed by T_a to the model placed by T_b (nearest
        points: a symmetric model turned onto itself is at distance ~0)."""
        return float(self._nearest(T_a, T_b).mean())

    def _nearest(self, T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
        d, _ = cKDTree(self.placed(T_b)).query(self.placed(T_a), k=1)
        return d

    def differs(self, T_a: np.ndarray, T_b: np.ndarray) -> bool:
        """A different placed shape: more than 15 % of either placement lies farther than
        the loose tolerance from the other (a symmetric model turned onto itself does not)."""
        tau = self.tol.loose
        return bool((self._nearest(T_a, T_b) > tau).mean() > 0.15 or (self._nearest(T_b, T_a) > tau).mean() > 0.15)

    def same(self, T_a: np.ndarray, T_b: np.ndarray) -> bool:
        """Two hypotheses that place the model within half the loose tolerance (consensus)."""
        return self.shape_distance(T_a, T_b) <= 0.5 * self.tol.loose

    def alternates(self, T: np.ndarray, turns: int = 4) -> list[np.ndarray]:
        """The poses a look-alike or a half view confuses most, as starting points for ICP.

        Each turn is about an axis through the placed model's centre, and the turned pose is
        `recentre`d before ICP refines it. With the map's up axis known: T turned about the up axis by k * 360/turns degrees; when the
        reference also declares its up axis, T is first stood upright (the smallest rotation
        taking its up onto the map's) and the upright pose is one of the alternates (k = 0).
        Without an up axis: T turned by 180 degrees about each principal axis of the placed
        model (front/back, left/right, upside down)."""
        T = np.asarray(T, dtype=np.float64)
        placed = self.placed(T)
        centres = (placed.mean(axis=0),)
        up = self.up
        out = []
        if up is None:
            _, _, vt = np.linalg.svd(placed - centres[0], full_matrices=False)
            for c in centres:
                out += [_about(c, axis_angle(axis, np.pi)) @ T for axis in vt]
            return out
        for c in centres:
            start, ks = T, range(1, turns)
            if self.ref_up is not None:
                start, ks = _about(c, rotation_between(T[:3, :3] @ self.ref_up, up)) @ T, range(turns)
            out += [_about(c, axis_angle(up, 2.0 * np.pi * k / turns)) @ start for k in ks]
        return out


    def slides(self, T: np.ndarray, fraction: float = 0.25, elongation: float = 1.25) -> list[np.ndarray]:
        """T moved along the placed model's longest horizontal axis by `fraction` of its length,
        both ways (maps with an up axis; models at least `elongation` times longer than wide):
        a partial view of a sofa or a bench lets ICP settle with the model slid along itself,
        and the pose it should have found starts from here. Not `recentre`d (that would slide
        it back)."""
        up = self.up
        if up is None or fraction <= 0:
            return []
        T = np.asarray(T, dtype=np.float64)
        placed = self.placed(T)
        up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        flat = placed - np.outer(placed @ up, up)
        flat = flat - flat.mean(axis=0)
        _, _, vt = np.linalg.svd(flat, full_matrices=False)
        axis = vt[0] - (vt[0] @ up) * up
        axis /= np.linalg.norm(axis)
        proj = flat @ axis
        across = flat @ np.cross(up, axis)
        length, width = float(proj.max() - proj.min()), float(across.max() - across.min())
        if length < elongation * width:
            return []               # a chair or a round table: nothing to slide along
        step = fraction * length
        out = []
        for sign in (1.0, -1.0):
            Ts = T.copy()
            Ts[:3, 3] += sign * step * axis
            out.append(Ts)
        return out

    def recentre(self, T: np.ndarray, iterations: int = 6) -> np.ndarray:
        """T moved (translation only) until the observation sits on the placed model: trimmed
        nearest-point steps with no distance limit, so a turned alternate that starts a
        model-size offset away is brought within ICP's reach."""
        T = np.asarray(T, dtype=np.float64).copy()
        tree, model = self.scorer.model_sample_tree(self.reference), self.sample
        R, t = T[:3, :3], T[:3, 3]
        obs = self.observed
        if self.split:                                     # only the part the model claims
            mask = self.claimed_mask(T)
            obs = obs[mask] if mask.sum() >= 10 else obs
        obs = obs if len(obs) <= 2000 else obs[np.linspace(0, len(obs) - 1, 2000).astype(int)]
        for _ in range(iterations):
            obs_model = (obs - t) @ R                      # observation in the model frame
            d, idx = tree.query(obs_model, k=1)
            keep = d <= np.quantile(d, 0.8)
            shift = (obs_model[keep] - model[idx[keep]]).mean(axis=0)
            t = t + R @ shift
            if np.linalg.norm(shift) < 1e-4:
                break
        T[:3, 3] = t
        return T


def connection_radius(voxel: float, tol) -> float:
    """Rule 8's connection radius: points this close belong to one surface (a few point
    spacings: the map's voxel, the pair's fit distance)."""
    return max(2.5 * voxel, 1.5 * tol.fit)


def components(points: np.ndarray, radius: float, keep: np.ndarray | None = None) -> np.ndarray:
    """Connected-component labels of `points` under a radius graph; a point outside `keep`
    (a mask) joins no edge and is a component of its own."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    if keep is not None and len(pairs):
        pairs = pairs[keep[pairs[:, 0]] & keep[pairs[:, 1]]]
    n = len(points)
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)[1]


def contact_share(part: np.ndarray, points: np.ndarray, radius: float) -> float:
    """Rule 8's contact: the share of `points` within `radius` of `part` (0 for no points)."""
    d, _ = cKDTree(part).query(points, k=1, distance_upper_bound=radius)
    return float(np.isfinite(d).sum() / max(len(points), 1))


def share(value: float, bar: float) -> str:
    """`value` as a percentage for a reason, with a decimal where whole percents would print it
    as its bar ("spans only 59.8 % ... (< 60 %)", not "60 % (< 60 %)")."""
    return f"{value:.1%}" if round(value * 100) == round(bar * 100) else f"{value:.0%}"


def base_height_gap(placed: np.ndarray, observed: np.ndarray, up: np.ndarray, band: float) -> float:
    """How far (m, along `up`) the placed model's base lies above the base of its observation:
    the lowest `band` of each. A real scan misses thin legs, in the reference and in the map
    alike: an upright model whose base is where the observed object's base is does not float
    above the evidence, even where nothing under it was seen (rule 3's exception)."""
    h_model, h_obs = placed @ up, observed @ up
    return float(np.median(h_model[h_model <= h_model.min() + band]) - np.median(h_obs[h_obs <= h_obs.min() + band]))


def width_share(placed: np.ndarray, observed: np.ndarray, up: np.ndarray) -> float:
    """The observation's span over the placed model's along the model's largest horizontal
    axis (spans between the 2nd and 98th percentiles): a sweep sees a piece of furniture's
    width, so a model far wider than all that was seen claims an object it cannot account for."""
    centred = placed - placed.mean(axis=0)
    flat = centred - np.outer(centred @ up, up)
    axis = np.linalg.svd(flat, full_matrices=False)[2][0]
    pm, po = placed @ axis, np.asarray(observed) @ axis
    span_m = float(np.percentile(pm, 98) - np.percentile(pm, 2))
    span_o = float(np.percentile(po, 98) - np.percentile(po, 2))
    return float(span_o / span_m) if span_m > 1e-6 else 1.0


def _about(centre: np.ndarray, R: np.ndarray) -> np.ndarray:
    """4x4: rotate by R about `centre`."""
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, centre - R @ centre
    return M


def colour_disagreement(ref_points: np.ndarray, ref_colors: np.ndarray | None, T_map_ref: np.ndarray,
                        observed: np.ndarray, observed_colors: np.ndarray | None, distance: float,
                        min_points: int = 50, tree: cKDTree | None = None) -> float | None:
    """How far the observed colours are from the placed reference's where the two surfaces meet
    (rule 11): each observed point within `distance` of the placed reference is paired with its
    nearest reference point; each side's colours are divided by their mean over the pairs, per
    channel (one scan's exposure and white balance against another's), and the result is the
    median over the pairs of the mean absolute channel difference (0: the same colours; a
    look-alike of another fabric 0.3-0.5). None without colours on both sides or with fewer
    than `min_points` pairs. `tree`: a KD-tree over `ref_points` (the scorer's, `Scorer.model_tree`);
    the observation is moved into the reference's frame, as `Scorer.score` does."""
    if ref_colors is None or observed_colors is None:
        return None
    ref_colors, observed_colors = np.asarray(ref_colors, float), np.asarray(observed_colors, float)
    if len(ref_colors) != len(ref_points) or len(observed_colors) != len(observed) or not len(ref_points):
        return None
    tree = tree if tree is not None else cKDTree(np.asarray(ref_points, float))
    T = np.asarray(T_map_ref, dtype=np.float64)
    obs_ref = (np.asarray(observed, float) - T[:3, 3]) @ T[:3, :3]       # R^T (p - t)
    d, idx = tree.query(obs_ref, k=1, distance_upper_bound=distance)
    near = np.isfinite(d)
    if int(near.sum()) < min_points:
        return None
    a, b = observed_colors[near], ref_colors[idx[near]]
    a = a / np.maximum(a.mean(axis=0), 1e-3)
    b = b / np.maximum(b.mean(axis=0), 1e-3)
    return float(np.median(np.abs(a - b).mean(axis=1)))
