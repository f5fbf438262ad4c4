# @package _global_
# Paper Table 3: unweighted (e = 0) and w = v^e for e = 1, 1.5, 2, 2.5. The ensemble is trained once (the first job);
# the other jobs find it trained (its folder is keyed without the solver) and re-solve from cached detections.
# Same as: python src/train.py -m experiment=cpu_ensemble solver.weight_exponent=0,1,1.5,2,2.5
# or, on an existing run: python src/localize.py -m run_dir=<run> solver.weight_exponent=0,1,1.5,2,2.5
defaults:
  - override /experiment: cpu_ensemble  # independent networks, as the paper's ensembles (the quickstart: one network)
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      solver.weight_exponent: 0,1,1.5,2,2.5
