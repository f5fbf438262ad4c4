"""`python src/prepare.py`: see conf/prepare.yaml and the README. All logic lives in sldstar.pipelines.prepare."""

import hydra
from omegaconf import DictConfig

from sldstar.pipelines.job_dirs import register_resolvers

register_resolvers()  # before Hydra composes the config: conf/hydra/default.yaml names sweep folders with it


@hydra.main(version_base="1.3", config_path="../conf", config_name="prepare")
def main(cfg: DictConfig):
    # imported once Hydra has parsed the command line: --help, --cfg and a bad override answer without
    # loading open3d, pycolmap and the scene generator (seconds)
    from sldstar.pipelines.prepare import run

    return run(cfg)


if __name__ == "__main__":
    main()
