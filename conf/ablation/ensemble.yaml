# @package _global_
# Paper Table 2, quick CPU variant: its core comparison at a fifth of the landmarks. One network of 60 landmarks
# (the paper's 300x1) against 3 and 4 networks of 20 (100x3, 100x4), and the same 20-landmark blocks as 1 and 2
# networks, so recall is measured against the number of networks b = 1..4 at a fixed a.
# Same as: python src/train.py -m experiment=cpu_ensemble ensemble=60x1,20x1,20x2,20x3,20x4
# Members with equal keys are shared (default partition: contiguous blocks), so the 11 members are 5 networks
# (60x1 and 20 x blocks 0-3), about 2 hours with experiment=cpu_reference on 2 CPU cores. The paper's 125 x b
# rows scaled the same way (25x6, 25x8, 25x12) are 12 more networks, about 5 hours more here; add them with
# python src/train.py -m ensemble=25x6,25x8,25x12 experiment=cpu_reference.
defaults:
  - override /experiment: cpu_ensemble  # independent networks, as the paper's ensembles (the quickstart: one network)
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      ensemble: 60x1,20x1,20x2,20x3,20x4
