"""The installed search-path plugin puts our groups on an unrelated Hydra app's search path."""

from __future__ import annotations

import subprocess
import sys

import pytest
from omegaconf import DictConfig

from conceptgraphs_refobj.config import build_stage, stage_node
from conceptgraphs_refobj.errors import ConfigError
from support import HOST_APP, host_cfg



def test_plugin_is_discovered():
    from hydra.core.plugins import Plugins
    from hydra.plugins.search_path_plugin import SearchPathPlugin

    names = [p.__name__ for p in Plugins.instance().discover(SearchPathPlugin)]
    assert "ConceptGraphsRefobjSearchPathPlugin" in names


def test_info_searchpath_lists_our_configs():
    p = subprocess.run([sys.executable, str(HOST_APP / "host.py"), "--info", "searchpath"], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "pkg://conceptgraphs_refobj.conf" in p.stdout


def test_refine_on_composes_into_the_host_config():
    cfg = host_cfg(["+refine=on"])
    assert cfg.stride == 10 and cfg.downsample_voxel_size == 0.01     # the host's own settings survive
    node = stage_node(cfg)
    assert isinstance(node, DictConfig) and node.enabled
    assert node.registrar._target_.endswith("FPFHRegistrar") and node.strategy.mode == "best_of"
    assert build_stage(node).registrars


def test_refine_overrides_and_off():
    cfg = host_cfg(["+refine=on", "strategy@refine.strategy=paper", "acceptance@refine.acceptance=threshold",
                    "refine.acceptance.fitness_threshold=0.8"])
    assert stage_node(cfg).acceptance.fitness_threshold == 0.8 and stage_node(cfg).strategy.mode == "first_accept"
    assert build_stage(stage_node(cfg)).verifier.policy.name == "threshold"
    assert stage_node(host_cfg(["+refine=off"])).enabled is False
    assert stage_node(host_cfg([])) is None


def test_unknown_group_string_fails_loudly():
    from omegaconf import OmegaConf

    with pytest.raises(ConfigError, match="hydra.searchpath"):
        stage_node(OmegaConf.create({"refine": "on"}))
