# @package _global_
# Paper Table 1, quick CPU variant: one network with 20, 40, 60, 80 landmarks (nested: first k of the ordered set).
# Same as: python src/train.py -m experiment=cpu_ensemble ensemble=20x1,40x1,60x1,80x1
defaults:
  - override /experiment: cpu_ensemble  # independent networks, as the paper's ensembles (the quickstart: one network)
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      ensemble: 20x1,40x1,60x1,80x1
