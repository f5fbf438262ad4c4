# @package _global_
# Same as: python src/train.py -m experiment=indoor6_sldstar ensemble=300x1 architecture=sld,sldstar
defaults:
  - override /experiment: indoor6_sldstar
  - override /ensemble: 300x1
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      architecture: sld,sldstar
