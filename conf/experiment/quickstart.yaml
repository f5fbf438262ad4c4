# @package _global_
# The default of `python src/train.py`: the CPU settings of experiment=cpu_ensemble (the synthetic scene at 640x352,
# ImageNet weights, the focal loss, 64 px patches, the colour cast and the wider view jitter, quadratic peaks,
# detections refined across input scales, the re-triangulated landmark points) with the scene's 1000 landmarks as
# one head on the shared backbone, 20 epochs, and a second, uniform RANSAC after PROSAC (below). Shows a working
# localizer (every stage: generation, preparation, training, evaluation) in about 20 minutes on 2 CPU cores (12-21
# measured, as fast as the host is: docs/cpu_training.md, "The quickstart");
# `experiment=cpu_reference` trains the same network for 34 epochs, `experiment=cpu_ensemble` the paper's two
# independent networks of 500 for 8 epochs each.
defaults:
  - cpu_ensemble
  # one head of 1000 for 16 epochs against two networks of 500 for 8 each (the quickstart before, cpu_ensemble), under
  # a rule written before the runs: on the far val sessions of seeds 9, 8, 14, 15 (one training each) 100 / 240 /
  # 357.5 summed points within 1 / 2 / 5 cm-deg against 92.5 / 197.5 / 320, in 0.95 times the job time
  # (docs/cpu_training.md, "The quickstart"); 20 epochs against 16 under a second rule on the same sessions: 140 / 267.5 /
  # 365 against 100 / 240 / 357.5
  - override /model: sldstar_shared
  - override /ensemble: 1000x1
optim:
  lr_step_epochs: 13         # halved once after 0.65 of the budget, as cpu_reference (22 of 34)
trainer:
  max_epochs: 20
  # 16 val images every other epoch (cpu_reference's reason: the best epochs are the last ones); last.ckpt every epoch
  check_val_every_n_epoch: 2
solver:
  # a plain RANSAC after PROSAC, the pose with more inliers kept (not in the paper; the solver group's [prosac] is the
  # paper's): adopted under the rule written before its val runs, met on the 20-epoch trainings' far val sessions of
  # seeds 9 / 8 / 14 / 15 (140 / 267.5 / 367.5 summed points within 1 / 2 / 5 cm-deg against 140 / 267.5 / 365; the
  # default val sessions of seeds 0 / 9 / 18 / 19 / 21 and cpu_reference's of 20 / 11 / 12 unchanged). 1-9 ms more a
  # query image here (docs/cpu_training.md, "A uniform RANSAC after PROSAC")
  ransac_samplers: [prosac, uniform]
  # where the networks at 0.75, 1.25 or 1.5 times the input size put a landmark elsewhere than the native input (or
  # find one it misses), that position joins the matches as a further candidate, at half the weight, and RANSAC keeps
  # what agrees with the pose, one match a landmark (not in the paper; sldstar.localization.detections, "Candidates
  # across input scales"): on the far val sessions of seeds 9 / 8 / 14 / 15 (the 20-epoch trainings) 155 / 277.5 /
  # 377.5 summed points within 1 / 2 / 5 cm-deg against 140 / 267.5 / 367.5, on cpu_reference's default val sessions
  # of seeds 9 / 8 / 11 / 12 290 / 367.5 / 397.5 against 285 / 360 / 385; the 0.75 input adds about 0.1 s to the
  # 1.3-1.5 s of network time a query image here (docs/cpu_training.md, "Candidates across input scales")
  candidate_scales: [0.75, 1.25, 1.5]
