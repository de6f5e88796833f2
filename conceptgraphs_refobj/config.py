"""Builders: one function per family, from a composed Hydra/OmegaConf node to objects.

`cfg` below is the *stage node*: the app's root in `python -m
conceptgraphs_refobj.refine`, `cfg.refine` in a host app (`+refine=on`).

This is where configured paths become real ones: every relative path (weights, `cache_dir`,
a reference library) is taken relative to where the user ran the command, also under Hydra,
whose run directory may be the working directory by then (`resolve_path`). The objects built
here never look at Hydra: a registrar gets its weights as a path and its on-disk store as an
object (`registration.cache.DiskCache`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, ListConfig, OmegaConf

from .errors import ConfigError

CONFIG_MODULE = "conceptgraphs_refobj.conf"


def stage_node(cfg: DictConfig) -> DictConfig | None:
    """The `refine` node of a host config; fail loudly if Hydra never found our group.

    Without our config group on the search path, `+refine=on` sets `cfg.refine`
    to the plain string "on" (or True when YAML reads `on` as a boolean).
    """
    node = cfg.get("refine") if isinstance(cfg, DictConfig) else None
    return None if node is None else checked_stage_node(node)


def checked_stage_node(node):
    """`node` when it is a stage config (a `DictConfig`); ConfigError saying why it is not."""
    if not isinstance(node, DictConfig):
        raise ConfigError(
            f"cfg.refine is the plain value {node!r}, not the stage config: Hydra did not find the "
            "'refine' config group. Install conceptgraphs_refobj (its Hydra search-path plugin "
            f"adds pkg://{CONFIG_MODULE}) or add `hydra.searchpath=[pkg://{CONFIG_MODULE}]`.")
    return node


def number(node, key: str, default, *, positive: bool = False, minimum: float | None = None,
           nullable: bool = False, integer: bool = False, name: str | None = None):
    """`node[key]` as a number (`default` when absent), or a ConfigError naming `name` (the key
    as the user writes it) and the value: `positive` (> 0), `minimum` (>=), `nullable` (null
    allowed), `integer` (a whole number)."""
    value = node.get(key, default) if hasattr(node, "get") else default
    return checked_number(value, name or key, positive=positive, minimum=minimum, nullable=nullable,
                          integer=integer)


def checked_number(value, name: str, *, positive: bool = False, minimum: float | None = None,
                   nullable: bool = False, integer: bool = False):
    """`value` as a number, checked as `number` checks a key's value."""
    if value is None:
        if nullable:
            return None
        raise ConfigError(f"{name} must be a number, got null")
    what = "a whole number" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{name} must be {what}{' or null' if nullable else ''}, got {value!r}")
    if not math.isfinite(float(value)):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    if integer and float(value) != int(value):
        raise ConfigError(f"{name} must be a whole number, got {value!r}")
    value = int(value) if integer else float(value)
    if (positive and not value > 0) or (minimum is not None and value < minimum):
        bound = "> 0" if positive else f">= {minimum:g}"
        raise ConfigError(f"{name} must be {bound}, got {value!r}")
    return value


def _required(node: DictConfig, key: str):
    if key not in node or node[key] is None:
        raise ConfigError(f"stage config lacks '{key}' (compose it from conf/refine/on.yaml)")
    return node[key]


def build_embedder(node: DictConfig):
    """The text/CLIP embedder; its local model paths (`model_path`, `checkpoint`) are relative
    to where the command was run, like every other path (not to Hydra's run folder)."""
    from hydra.utils import instantiate
    from omegaconf import open_dict

    emb = _required(node, "embedder").copy()
    with open_dict(emb):
        for key in ("model_path", "checkpoint"):
            if isinstance(emb.get(key), str) and emb[key].strip():
                emb[key] = str(resolve_path(emb[key]))
    return instantiate(emb)


def resolve_path(value) -> Path:
    """A configured path as an absolute one: relative to where the user ran the command."""
    from hydra.utils import to_absolute_path

    p = Path(str(value)).expanduser()
    return p if p.is_absolute() else Path(to_absolute_path(str(p)))


def build_store(cache_dir):
    """The on-disk store of reference preprocessing for `cache_dir` (None: no store)."""
    if not cache_dir:
        return None
    from .registration.cache import DiskCache

    return DiskCache(resolve_path(cache_dir))


def build_registrars(node: DictConfig) -> list:
    """One registrar per configured voxel size (`voxel_size` may be a number or a list).

    A registrar node with `members: [a, b]` combines the registrars configured under its keys
    `a` and `b`, tried in that order (e.g. `registrar=combined`: FPFH, then PREDATOR). A member
    whose `cache_dir` is null uses the stage's `cache_dir`."""
    reg_cfg = _required(node, "registrar")
    members = reg_cfg.get("members")
    if members is not None:
        if not members:
            raise ConfigError("registrar.members is an empty list")
        out = []
        for name in members:
            if name not in reg_cfg or not isinstance(reg_cfg[name], DictConfig):
                raise ConfigError(f"registrar.members names '{name}', but registrar.{name} is not a registrar config")
            out += _build_family(reg_cfg[name], node.get("cache_dir"))
        return out
    return _build_family(reg_cfg, node.get("cache_dir"))


def _build_family(reg_cfg: DictConfig, cache_dir) -> list:
    """`cache_dir` (the registrar's own, else the stage's) becomes the registrar's `store`;
    a relative `weights` path is resolved against where the command was run."""
    from hydra.utils import instantiate
    from omegaconf import open_dict

    reg_cfg = reg_cfg.copy()
    with open_dict(reg_cfg):
        own = reg_cfg.pop("cache_dir", None)
        if isinstance(reg_cfg.get("weights"), str) and reg_cfg.weights.strip():
            reg_cfg.weights = str(resolve_path(reg_cfg.weights))
    store = build_store(own or cache_dir)
    extra = {"store": store} if store is not None else {}
    voxels = reg_cfg.get("voxel_size")
    if isinstance(voxels, (ListConfig, list, tuple)):
        values = [checked_number(v, "registrar.voxel_size", positive=True) for v in voxels]
        if not values:
            raise ConfigError("registrar.voxel_size is an empty list")
        return [instantiate(reg_cfg, voxel_size=v, **extra) for v in values]
    number(reg_cfg, "voxel_size", None, positive=True, name="registrar.voxel_size")
    return [instantiate(reg_cfg, **extra)]


MOVED_TO_ACCEPTANCE = ("acceptance", "fitness_threshold", "min_coverage")


def build_strategy(node: DictConfig):
    from hydra.utils import instantiate

    strategy = _required(node, "strategy")
    sizes = strategy.get("voxel_sizes")
    if sizes is not None and (not isinstance(sizes, (ListConfig, list, tuple)) or len(sizes) == 0):
        raise ConfigError(f"strategy.voxel_sizes must be a non-empty list of sizes, or null (the registrar's), "
                          f"got {sizes!r}")
    moved = [k for k in MOVED_TO_ACCEPTANCE if k in strategy]
    if moved:
        raise ConfigError(f"strategy.{moved[0]} is no strategy setting: the acceptance rule set is the "
                          "`acceptance` group (acceptance=adaptive | acceptance=threshold), its bars "
                          "acceptance.fitness_threshold and acceptance.min_coverage")
    return instantiate(strategy)


def build_matcher(node: DictConfig):
    from .match import Matcher

    return Matcher(**OmegaConf.to_container(node.get("matcher", {}), resolve=True))


def build_scorer(node: DictConfig):
    from .registration.base import Scorer

    kw = OmegaConf.to_container(node.get("scorer", {}), resolve=True)
    return Scorer(store=build_store(node.get("cache_dir")), **kw)


def build_verifier(node: DictConfig):
    """The acceptance rules: the policy (`acceptance` node, `_target_` one of `verify.Adaptive`
    or `verify.PaperThreshold`, with its bars) and the `verify` node's settings."""
    from hydra.utils import instantiate

    from .verify import AcceptancePolicy, Verifier

    kw = OmegaConf.to_container(node.get("verify", {}) or {}, resolve=True)
    clash = {"mode", "policy", "fitness_threshold", "min_coverage"} & set(kw)
    if clash:
        raise ConfigError(f"verify.{sorted(clash)[0]} is set in the acceptance node (acceptance=adaptive | "
                          "threshold, acceptance.fitness_threshold, acceptance.min_coverage)")
    policy = instantiate(_required(node, "acceptance"))
    if not isinstance(policy, AcceptancePolicy):
        raise ConfigError(f"acceptance._target_ must build an acceptance policy (verify.Adaptive, "
                          f"verify.PaperThreshold), got {type(policy).__name__}")
    return Verifier(policy=policy, **kw)


def build_stage(node: DictConfig, embedder=None):
    """The whole RefineStage; `embedder` lets a host hand over its already-loaded CLIP."""
    from hydra.errors import InstantiationException

    from .stage import RefineStage

    number(node, "fallback_voxel_size", 0.01, positive=True)
    try:
        strategy = build_strategy(node)
        return RefineStage(
            embedder=embedder if embedder is not None else build_embedder(node),
            matcher=build_matcher(node),
            registrars=build_registrars(node),
            strategy=strategy,
            scorer=build_scorer(node),
            verifier=build_verifier(node),
            seed=number(node, "seed", 0, minimum=0, integer=True),
            duplicate_max=number(node, "duplicate_max", 0.5),
            absorb=as_flag(node, "absorb", True),
            absorb_min=number(node, "absorb_min", 0.8),
            split=as_flag(node, "split", True),
            rest_pass=as_flag(node, "rest_pass", True),
            rest_unexplained=as_flag(node, "rest_unexplained", True),
            rest_contact_max=number(node, "rest_contact_max", 0.12, minimum=0.0),
            output_voxel_size=number(node, "output_voxel_size", None, positive=True, nullable=True),
            progress=as_flag(node, "progress", True),
            workers=node.get("workers", 1),
        )
    except (TypeError, ValueError, InstantiationException) as exc:
        cause = exc.__cause__ if isinstance(exc, InstantiationException) and exc.__cause__ else exc
        raise ConfigError(f"invalid stage config: {cause}") from exc


# a model sampled to more points than this is refused before any is drawn: 20 M points are 480 MB
# of float64 coordinates, and the registration thins a model to its voxel (a few thousand) anyway
MAX_REFERENCE_POINTS = 20_000_000


def as_flag(node, key: str, default: bool) -> bool:
    """`node[key]` as a boolean (`default` when absent or null). A word is refused: Hydra reads
    `overwrite=no` or `absorb=off` as the text 'no' / 'off', which `bool()` takes for true."""
    value = node.get(key, default) if hasattr(node, "get") else default
    if value is None:
        return default
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ConfigError(f"{key} must be true or false, got {value!r}")


def load_stage_library(node: DictConfig, refs_dir):
    """The reference library, sampled as the stage config says."""
    from .io.references import Sampling, load_library

    n_points = number(node, "reference_points", None, nullable=True, integer=True)
    density = number(node, "reference_density", 10000.0)
    max_points = number(node, "reference_max_points", 200000, integer=True)
    seed = number(node, "seed", 0, integer=True)
    if n_points is not None and n_points < 10:
        raise ConfigError(f"reference_points must be >= 10 (or null), got {n_points}")
    if max_points > MAX_REFERENCE_POINTS or (n_points or 0) > MAX_REFERENCE_POINTS:
        key, value = ("reference_points", n_points) if (n_points or 0) > MAX_REFERENCE_POINTS \
            else ("reference_max_points", max_points)
        raise ConfigError(f"{key} must be at most {MAX_REFERENCE_POINTS:,} points per model, got {value:,} "
                          f"(the stage thins a model to its registration voxel anyway)")
    if seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed}")
    if not density > 0 or max_points < 10:
        raise ConfigError("reference_density must be > 0 and reference_max_points >= 10")
    sampling = Sampling(n_points=n_points, density=density, max_points=max_points)
    return load_library(refs_dir, seed=seed, sampling=sampling)


def cli_path(cfg: DictConfig, key: str, usage: str):
    """`cfg[key]` as an absolute path (relative to where the user ran the command)."""
    from omegaconf.errors import MissingMandatoryValue

    try:
        value = cfg[key]
    except MissingMandatoryValue:
        value = None
    if value is None or str(value).strip() == "":     # `???` merged onto a default of null stays null
        raise ConfigError(f"missing required argument {key}=... (usage: {usage})") from None
    if not isinstance(value, str):                   # `out=[x.pkl.gz]`, `render=true`: no file name
        raise ConfigError(f"{key} must be a file name, got {value!r} (a {type(value).__name__})")
    return resolve_path(value)
