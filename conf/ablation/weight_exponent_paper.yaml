# @package _global_
# Same as: python src/train.py -m experiment=indoor6_sldstar solver.weight_exponent=0,1,1.5,2,2.5
defaults:
  - override /experiment: indoor6_sldstar
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      solver.weight_exponent: 0,1,1.5,2,2.5
