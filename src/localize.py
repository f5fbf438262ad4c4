"""`python src/localize.py`: see conf/localize.yaml and the README. All logic lives in sldstar.pipelines.localize."""

import hydra
from omegaconf import DictConfig

from sldstar.pipelines.job_dirs import register_resolvers

register_resolvers()  # before Hydra composes the config: conf/hydra/default.yaml names sweep folders with it


@hydra.main(version_base="1.3", config_path="../conf", config_name="localize")
def main(cfg: DictConfig):
    # imported once Hydra has parsed the command line: --help, --cfg and a bad override answer without
    # loading torch and Lightning (seconds)
    from sldstar.pipelines.localize import run

    return run(cfg)


if __name__ == "__main__":
    main()
