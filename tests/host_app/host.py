"""A minimal Hydra app that knows nothing about conceptgraphs_refobj (used by the plugin tests)."""

import hydra
from omegaconf import DictConfig, OmegaConf


@hydra.main(version_base=None, config_path="conf", config_name="rerun_realtime_mapping")
def main(cfg: DictConfig) -> None:
    print(OmegaConf.to_yaml(cfg))


if __name__ == "__main__":
    main()
