# @package _global_
# Paper section 3.4: partition criteria at equal ensemble size (quick CPU variant: experiment=cpu_ensemble).
# Same as: python src/train.py -m experiment=cpu_ensemble partition=default,random,kmeans,fps
# experiment=cpu_reference trains all its landmarks as one part: add ensemble=500x2 (cpu_ensemble's) or more parts to compare criteria.
defaults:
  - override /experiment: cpu_ensemble  # independent networks, as the paper's ensembles (the quickstart: one network)
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      partition: default,random,kmeans,fps
