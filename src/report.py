"""`python src/report.py`: see conf/report.yaml and the README. All logic lives in sldstar.pipelines.report."""

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="../conf", config_name="report")
def main(cfg: DictConfig):
    from sldstar.pipelines.report import run

    return run(cfg)


if __name__ == "__main__":
    main()
