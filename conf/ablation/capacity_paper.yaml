# @package _global_
# Paper Table 1: one SLD* network with 100, 200, 300, 400 landmarks.
# Same as: python src/train.py -m experiment=indoor6_sldstar ensemble=100x1,200x1,300x1,400x1
defaults:
  - override /experiment: indoor6_sldstar
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      ensemble: 100x1,200x1,300x1,400x1
