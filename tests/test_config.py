"""Every config option composes (real Hydra) and instantiates."""

from __future__ import annotations

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from conceptgraphs_refobj.config import build_registrars, build_stage, build_strategy, stage_node
from conceptgraphs_refobj.embed.openclip import OpenClipEmbedder
from conceptgraphs_refobj.errors import ConfigError
from conceptgraphs_refobj.registration.fpfh import FPFHRegistrar
from conceptgraphs_refobj.registration.predator.registrar import PredatorRegistrar
from conceptgraphs_refobj.strategy import Strategy
from support import compose_app

CONF = Path(__file__).resolve().parents[1] / "conf"
REGISTRAR_TYPES = {"fpfh": FPFHRegistrar, "predator": PredatorRegistrar, "predator_official": PredatorRegistrar,
                   "combined": (FPFHRegistrar, PredatorRegistrar)}


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def test_groups_are_not_empty():
    assert {"fpfh", "predator", "combined"} <= set(options("registrar"))
    assert {"default", "paper"} <= set(options("strategy"))
    assert {"sentence", "openclip"} <= set(options("embedder"))
    assert {"on", "off"} <= set(options("refine"))


@pytest.mark.parametrize("registrar", options("registrar"))
@pytest.mark.parametrize("strategy", options("strategy"))
def test_registrar_and_strategy_options_instantiate(registrar, strategy):
    cfg = compose_app([f"registrar={registrar}", f"strategy={strategy}", "map=a", "refs=b", "out=c"])
    regs = build_registrars(cfg)
    assert regs and all(isinstance(r, REGISTRAR_TYPES[registrar]) for r in regs)
    strat = build_strategy(cfg)
    assert isinstance(strat, Strategy)
    assert strat.schedule(regs, extent=1.0)


@pytest.mark.parametrize("embedder", options("embedder"))
def test_embedder_options_instantiate(embedder):
    cfg = compose_app([f"embedder={embedder}"])
    stage = build_stage(cfg)
    assert stage.embedder.space.split(":")[0] in {"sentence", "open_clip"}


def test_paper_strategy_schedule_is_the_papers():
    cfg = compose_app(["strategy=paper"])
    strat = build_strategy(cfg)
    sched = strat.schedule(build_registrars(cfg))
    assert [r.voxel_size for r in sched] == [0.02, 0.1]
    assert strat.retries == 3 and strat.mode == "first_accept"


def test_scalar_voxel_override_and_seed():
    cfg = compose_app(["registrar.voxel_size=0.05", "seed=3"])
    regs = build_registrars(cfg)
    assert [r.voxel_size for r in regs] == [0.05]
    assert build_stage(cfg).seed == 3


def test_bad_values_fail_clearly():
    with pytest.raises(ConfigError, match="strategy.mode"):
        build_stage(compose_app(["strategy.mode=sometimes"]))
    with pytest.raises(ConfigError, match="voxel_size must be > 0"):
        build_stage(compose_app(["registrar.voxel_size=-1"]))


def test_open_clip_without_local_weights_says_how_to_fix(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    emb = OpenClipEmbedder()
    with pytest.raises(ConfigError, match="embedder.checkpoint="):
        emb.find_checkpoint()
    with pytest.raises(ConfigError, match="does not exist"):
        OpenClipEmbedder(checkpoint=str(tmp_path / "nope.bin")).find_checkpoint()


def test_refine_string_means_the_group_was_not_found():
    for value in ("on", True):
        with pytest.raises(ConfigError, match="did not find the 'refine' config group"):
            stage_node(OmegaConf.create({"refine": value}))
    assert stage_node(OmegaConf.create({"other": 1})) is None
    assert stage_node(OmegaConf.create({"refine": {"enabled": True}})).enabled


def test_combined_registrar_is_fpfh_then_predator_and_bad_members_fail():
    cfg = compose_app(["registrar=combined", "map=a", "refs=b", "out=c"])
    regs = build_registrars(cfg)
    assert [r.name for r in regs] == ["fpfh"] * 3 + ["predator"] * 2
    assert [r.voxel_size for r in regs[3:]] == [0.025, 0.08]
    bad = compose_app(["registrar=combined", "registrar.members=[fpfh,icp]", "map=a", "refs=b", "out=c"])
    with pytest.raises(ConfigError, match="registrar.icp is not a registrar config"):
        build_registrars(bad)


def test_verify_settings_are_checked():
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.errors import ConfigError

    stage = build_stage(compose_app(["verify.min_quality=0.6", "acceptance=threshold"]))
    assert stage.verifier.min_quality == 0.6 and stage.verifier.policy.name == "threshold"
    assert build_stage(compose_app()).verifier.policy.name == "adaptive"
    with pytest.raises(ConfigError, match="min_quality"):
        build_stage(compose_app(["verify.min_quality=2"]))
    with pytest.raises(ConfigError, match="acceptance.fitness_threshold"):
        build_stage(compose_app(["+verify.fitness_threshold=0.8"]))
    with pytest.raises(ConfigError, match="acceptance.min_coverage must be in"):
        build_stage(compose_app(["acceptance.min_coverage=1.5"]))
    with pytest.raises(ConfigError, match="acceptance.fitness_threshold must be in"):
        build_stage(compose_app(["acceptance=threshold", "acceptance.fitness_threshold=0"]))
    assert build_stage(compose_app(["rest_contact_max=0.2"])).rest_contact_max == 0.2
    with pytest.raises(ConfigError, match="rest_contact_max must be in"):
        build_stage(compose_app(["rest_contact_max=1.5"]))
    # the settings that left the strategy say where they went
    for old in ("+strategy.acceptance=threshold", "+strategy.fitness_threshold=0.8", "+strategy.min_coverage=0.2"):
        with pytest.raises(ConfigError, match="no strategy setting: the acceptance rule set is the `acceptance` group"):
            build_stage(compose_app([old]))


def test_the_acceptance_rule_is_one_policy_object():
    """The `acceptance` group's `_target_` builds the policy, with its bars; the stage and the
    strategy ask it their questions (no mode strings compared); the strategy carries none of it."""
    from conceptgraphs_refobj.errors import ConfigError
    from conceptgraphs_refobj.verify import Adaptive, PaperThreshold, Verifier

    paper = build_stage(compose_app(["strategy=paper", "acceptance=threshold",
                                     "acceptance.fitness_threshold=0.8"])).verifier
    assert type(paper.policy) is PaperThreshold and paper.fitness_threshold == 0.8 and paper.min_coverage == 0.0
    assert paper.policy.fitness_gate and not (paper.policy.split or paper.policy.groups or paper.policy.first_look)
    ours = build_stage(compose_app()).verifier
    assert type(ours.policy) is Adaptive and ours.min_coverage == 0.15 and ours.fitness_threshold is None
    assert not ours.policy.fitness_gate
    strategy = build_stage(compose_app(["strategy=paper"])).strategy
    assert not any(hasattr(strategy, k) for k in ("acceptance", "fitness_threshold", "min_coverage"))
    assert build_stage(compose_app(["strategy=paper"])).verifier.policy.name == "adaptive"   # the schedule only
    assert type(Verifier(policy="threshold").policy) is PaperThreshold and Verifier().min_coverage == 0.15
    with pytest.raises(ValueError, match="must be one of"):
        Verifier(policy="strict")
    with pytest.raises(ConfigError, match="must build an acceptance policy"):
        build_stage(compose_app(["acceptance._target_=conceptgraphs_refobj.strategy.Strategy",
                                 "~acceptance.min_coverage"]))


def test_predator_official_yaml_spells_the_registrars_official_recipe():
    pytest.importorskip("torch")
    from conceptgraphs_refobj.registration.predator.registrar import OFFICIAL_RECIPE, RECIPE_KEYS

    cfg = compose_app(["registrar=predator_official"])
    assert {k: cfg.registrar[k] for k in RECIPE_KEYS} == {k: OFFICIAL_RECIPE[k] for k in RECIPE_KEYS}


def test_configured_paths_are_resolved_in_config_and_stores_injected(tmp_path, monkeypatch):
    """Relative weights and cache_dir are taken from where the command runs; the registrars and
    the scorer share one DiskCache object per folder and never see the path themselves."""
    pytest.importorskip("torch")
    import shutil

    from conceptgraphs_refobj.config import build_scorer
    from conceptgraphs_refobj.registration.cache import DiskCache
    from conceptgraphs_refobj.registration.predator.registrar import SHIPPED_WEIGHTS

    shutil.copy(SHIPPED_WEIGHTS, tmp_path / "w.pt")
    monkeypatch.chdir(tmp_path)
    cfg = compose_app(["registrar=combined", "registrar.predator.weights=w.pt", "cache_dir=feats"])
    regs = build_registrars(cfg)
    fpfh, pred = regs[0], regs[-1]
    assert isinstance(pred, PredatorRegistrar) and pred.weights == tmp_path / "w.pt"
    for r in (fpfh, pred, build_scorer(cfg)):
        assert isinstance(r.store, DiskCache) and r.store.root == tmp_path / "feats"
        assert not hasattr(r, "cache_dir")
    assert build_registrars(compose_app())[0].store is None          # no cache_dir: memory only
