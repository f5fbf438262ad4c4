# @package _global_
# Paper Table 2: a landmarks per network x b networks.
# Same as: python src/train.py -m experiment=indoor6_sldstar ensemble=200x1,300x1,100x3,100x4,125x6,125x8,125x12
# Members with equal keys are shared (default partition: contiguous blocks), so the 35 members are 18
# networks: 200x1, 300x1, 100 x blocks 0-3 and 125 x blocks 0-11.
defaults:
  - override /experiment: indoor6_sldstar
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      ensemble: 200x1,300x1,100x3,100x4,125x6,125x8,125x12
