"""PREDATOR registrar: learned overlap-aware features + correspondence RANSAC + ICP, on the
shared skeleton (`registration/skeleton.py`: RANSAC check, ICP tail, failure results,
reference-first arguments); only the correspondences are PREDATOR's.

Scale: the network was trained at `first_subsampling_dl` (2.5 cm for the shipped
model). At another `voxel_size` both clouds are scaled by first_dl / voxel_size
before the network sees them, so the network always works at the resolution
it was trained for; RANSAC and ICP run in metres.

Recipes (`recipe`): ``ours`` is what the shipped model was trained and tuned with (grid cells
anchored at the cloud's minimum, fixed neighbour limits, at most 3000 points per cloud, mutual
matches); ``official`` is the official PREDATOR demo's recipe for official checkpoints
(`OFFICIAL_RECIPE`, which conf/registrar/predator_official.yaml spells out, a test keeping the
two equal: the official preprocessing conventions, neighbour
limits calibrated on the pair unless given, the official loader's cap of 30,000 points, no
level-0 subsampling of a cloud already at the voxel, 1000 points per cloud sampled by overlap x
saliency, non-mutual feature matching, RANSAC at 5 cm / 50,000 iterations / confidence 0.999).
``auto`` (the default) is ``official`` when `preset` is given (an official checkpoint), else
``ours``. Settings left None take the recipe's value; explicit ones override it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..skeleton import CorrespondenceRegistrar, Correspondences
from .features import SUBSAMPLE_MODES, pair_batch, prepare_cloud

SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "small_refobj.pt"
RECIPES = ("auto", "ours", "official")
#: settings a recipe decides when they are left None
RECIPE_KEYS = ("n_points", "max_points", "mutual", "subsample", "neighbor_limits", "ransac_distance_factor",
               "ransac_max_iteration", "ransac_confidence", "edge_length_threshold")
OURS_RECIPE = {"n_points": 1000, "max_points": 3000, "mutual": True, "subsample": True, "neighbor_limits": None,
               "ransac_distance_factor": 2.0, "ransac_max_iteration": 50000, "ransac_confidence": 0.999,
               "edge_length_threshold": 0.9}


#: the official PREDATOR demo's recipe (Huang et al. 2021, the official repository's indoor demo
#: and loader); conf/registrar/predator_official.yaml spells the same values out
OFFICIAL_RECIPE = {"n_points": 1000, "max_points": 30000, "mutual": False, "subsample": "auto",
                   "neighbor_limits": None, "ransac_distance_factor": 2.0, "ransac_max_iteration": 50000,
                   "ransac_confidence": 0.999, "edge_length_threshold": 0.9}


def _our_format(weights) -> bool:
    """Whether `weights` (None: the shipped model) is a file in our own format (one that carries
    its network's settings), read only to tell."""
    from .checkpoint import FORMAT, read

    path = SHIPPED_WEIGHTS if weights is None else Path(weights).expanduser()
    if not path.is_file():
        return False
    try:
        return read(path).get("format") == FORMAT
    except Exception:  # noqa: BLE001 - an unreadable file is reported when the model is loaded
        return False


class PredatorRegistrar(CorrespondenceRegistrar):
    """PREDATOR at one voxel size.

    weights: path of a checkpoint (ours, or official with `preset`); None = the shipped small model.
    threads: torch intra-op threads during the forward pass (restored afterwards); None = torch's
        setting. One thread is much faster than two on a shared, loaded CPU and gives the same result.
    network: an in-memory `Predator` instead of `weights` (not a config option).
    weights: a path as given (relative to the working directory; `config.build_registrars`
        resolves a configured one against where the user ran the command).
    recipe: auto | ours | official (module docstring); None settings below come from it.
    n_points: points sampled per cloud by overlap x matchability before matching.
    max_points: cap on the points per cloud the network sees (a seeded random subset).
    mutual: keep only mutual nearest neighbours in feature space (official: False).
    subsample: level-0 grid subsampling at the network voxel: True, False (points used as they
        are, after scaling) or "auto" (skipped when it would keep >= 90 % of the points).
    neighbor_limits: per-level neighbour limits; None = the model's (ours) or calibrated on the
        pair the official way (official).
    gravity: off | auto | on: 6-DoF, or 4-DoF (2-point RANSAC on the network's matches, upright
        ICP) when the map's and the reference's up axes are both known (`skeleton.py`);
    gravity_max_tilt: a final free ICP is kept when it stays within this many degrees of upright.
    """

    name = "predator"

    def __init__(self, voxel_size: float = 0.025, weights: str | None = None, preset: str | None = None,
                 n_points: int | None = None, max_points: int | None = None, mutual: bool | None = None,
                 ransac_distance_factor: float | None = None, ransac_max_iteration: int | None = None,
                 ransac_confidence: float | None = None, edge_length_threshold: float | None = None,
                 icp_fine_voxel: float = 0.01, icp_max_iteration: int = 30, min_points: int = 20,
                 device: str = "cpu", threads: int | None = 1, network=None, recipe: str = "auto",
                 subsample=None, neighbor_limits=None, store=None, gravity: str = "off",
                 gravity_max_tilt: float = 5.0):
        if recipe not in RECIPES:
            raise ValueError(f"recipe must be one of {', '.join(RECIPES)}, got '{recipe}'")
        if recipe == "auto":         # an official checkpoint's recipe; our own files keep ours, preset or not
            recipe = "official" if preset is not None and network is None and not _our_format(weights) else "ours"
        self.recipe = recipe
        given = {"n_points": n_points, "max_points": max_points, "mutual": mutual, "subsample": subsample,
                 "neighbor_limits": neighbor_limits, "ransac_distance_factor": ransac_distance_factor,
                 "ransac_max_iteration": ransac_max_iteration, "ransac_confidence": ransac_confidence,
                 "edge_length_threshold": edge_length_threshold}
        base = OFFICIAL_RECIPE if recipe == "official" else OURS_RECIPE
        v = {k: (base[k] if given[k] is None else given[k]) for k in RECIPE_KEYS}
        if v["subsample"] not in SUBSAMPLE_MODES:
            raise ValueError(f"subsample must be true, false or auto, got {v['subsample']!r}")
        self.subsample = v["subsample"]
        self.neighbor_limits = None if v["neighbor_limits"] is None else tuple(int(x) for x in v["neighbor_limits"])
        self._init_shared(voxel_size, v["ransac_distance_factor"], v["ransac_max_iteration"], v["ransac_confidence"],
                          v["edge_length_threshold"], icp_fine_voxel, icp_max_iteration, min_points, store,
                          gravity, gravity_max_tilt)
        if weights is not None and not str(weights).strip():
            raise ValueError("registrar.weights is empty (leave it out, or null, for the shipped model; an unset "
                             "shell variable gives an empty value)")
        self.weights = Path(weights).expanduser() if weights is not None else SHIPPED_WEIGHTS
        if network is None and not self.weights.is_file():
            from .checkpoint import CheckpointError

            raise CheckpointError(self.weights, "PREDATOR weights file not found")
        self.preset = preset
        self.n_points = int(v["n_points"])
        self.max_points = int(v["max_points"])
        self.mutual = bool(v["mutual"])
        self.device = device
        self.threads = None if threads is None else int(threads)
        self._shared = {"model": None if network is None else network.eval(),
                        "cfg": None if network is None else network.cfg}

    @classmethod
    def from_model(cls, model, voxel_size: float = 0.025, **kwargs) -> "PredatorRegistrar":
        """A registrar around an in-memory network (validation during training)."""
        return cls(voxel_size, network=model, **kwargs)

    def __repr__(self) -> str:
        return f"PredatorRegistrar(voxel_size={self.voxel_size}, weights={self.weights.name}, recipe={self.recipe})"

    @property
    def style(self) -> str:
        """Neighbour/grid conventions of the recipe (`neighbors.STYLES`)."""
        return "official" if self.recipe == "official" else "ours"

    # -- network -------------------------------------------------------------------
    def model(self):
        if self._shared["model"] is None:
            from .checkpoint import load_model

            self._shared["model"], self._shared["cfg"] = load_model(self.weights, self.preset, self.device)
        return self._shared["model"], self._shared["cfg"]

    def _prepare(self, points: np.ndarray, seed: int) -> dict:
        """Network-scale level-0 points, their pyramid (and neighbourhood histogram) and the
        metric points."""
        _, cfg = self.model()
        scale = cfg.first_subsampling_dl / self.voxel_size
        prep = prepare_cloud(points, cfg, self.style, self.subsample, self.max_points, seed, scale)
        return {"pyramid": prep["pyramid"], "hist": prep["hist"],
                "metric": np.asarray(prep["points"], np.float64) / scale, "coarse": len(prep["pyramid"]["points"][-1])}

    def _reference_entry(self, points: np.ndarray) -> tuple[dict, tuple]:
        entry = self._entry(points)
        pkey = ("predator", round(self.voxel_size, 6), self.max_points, self.style, self.subsample)
        if pkey not in entry:
            entry[pkey] = self._prepare(points, seed=0)
        return entry, pkey

    def infer(self, ref: dict, obs: dict):
        """(ref feats, ref scores, obs feats, obs scores) as numpy; scores = overlap x matchability."""
        from .features import forward

        model, _ = self.model()
        pyramid, _ = pair_batch(ref, obs, self.neighbor_limits)
        feats, overlap, match = forward(model, pyramid, self.device, self.threads)
        n = len(ref["metric"])
        feats, score = feats.astype(np.float64), (overlap * match).astype(np.float64)
        return feats[:n], score[:n], feats[n:], score[n:]

    # -- correspondences -----------------------------------------------------------
    def _sample(self, score: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        n = min(self.n_points, len(score))
        p = score + 1e-12
        return np.sort(rng.choice(len(score), n, replace=False, p=p / p.sum()))

    def correspondences(self, ref_f, ref_s, obs_f, obs_s, seed: int) -> np.ndarray:
        """(K, 2) [obs index, ref index] pairs: mutual nearest neighbours in feature space."""
        rng = np.random.default_rng(seed)
        io, ir = self._sample(obs_s, rng), self._sample(ref_s, rng)
        sim = obs_f[io] @ ref_f[ir].T
        o2r = sim.argmax(axis=1)
        r2o = sim.argmax(axis=0)
        pairs = np.stack([np.arange(len(io)), o2r], axis=1)
        if self.mutual:
            mutual = r2o[o2r] == np.arange(len(io))
            if mutual.sum() >= 3:
                pairs = pairs[mutual]
        return np.stack([io[pairs[:, 0]], ir[pairs[:, 1]]], axis=1)

    # -- the skeleton's hook ----------------------------------------------------------
    def _correspondences(self, reference, observed, seed):
        entry, pkey = self._reference_entry(reference)
        ref = entry[pkey]
        obs = self._prepare(observed, seed)
        if min(len(ref["metric"]), len(obs["metric"])) < self.min_points or min(ref["coarse"], obs["coarse"]) < 2:
            return self.too_few_points()
        ref_f, ref_s, obs_f, obs_s = self.infer(ref, obs)
        corr = self.correspondences(ref_f, ref_s, obs_f, obs_s, seed)
        if len(corr) < 3:
            return f"{len(corr)} feature correspondences (< 3)"
        # a few mutual matches have few distinct triplets: drawing each ~5 times is enough
        n = len(corr)
        iterations = int(min(self.ransac_max_iteration, max(1000, 5 * n * (n - 1) * (n - 2) // 6)))
        return Correspondences(obs["metric"], ref["metric"], corr, iterations, {"correspondences": int(n)})
