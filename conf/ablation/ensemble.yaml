# @package _global_
# Paper Table 2, quick CPU variant: the a x b grid with a scaled down by 5 (same b, same shape).
# Same as: python src/train.py -m ensemble=40x1,60x1,20x3,20x4,25x6,25x8,25x12
# Members with equal keys are shared (default partition: contiguous blocks), so the 35 members are 18
# networks: 40x1, 60x1, 20 x blocks 0-3 and 25 x blocks 0-11.
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      ensemble: 40x1,60x1,20x3,20x4,25x6,25x8,25x12
