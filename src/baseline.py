"""`python src/baseline.py`: see conf/baseline.yaml and docs/baseline.md. The logic is in sldstar.pipelines.baseline."""

import hydra
from omegaconf import DictConfig

from sldstar.pipelines.job_dirs import register_resolvers

register_resolvers()  # before Hydra composes the config: conf/hydra/default.yaml names sweep folders with it


@hydra.main(version_base="1.3", config_path="../conf", config_name="baseline")
def main(cfg: DictConfig):
    from sldstar.pipelines.baseline import run

    return run(cfg)


if __name__ == "__main__":
    main()
