# @package _global_
# The configuration whose accuracy we track on CPU: the quickstart's setup (640x352, 300 landmarks, 64 px patches,
# ImageNet-initialised EfficientNet-Lite0 with the cheaper stride surgery, the focal loss, 1-cell heatmaps, quadratic
# sub-pixel peaks), all 300 landmarks as one head on the backbone (model=sldstar_shared, ensemble=300x1), trained for
# 36 epochs with the learning rate halved after 23: about 25 minutes on 2 cores. Each value was chosen on the val
# sessions (docs/cpu_training.md). The recipe before, two heads of 150 for 28 epochs: `ensemble=150x2
# trainer.max_epochs=28 optim.lr_step_epochs=18`; the paper's two independent networks in the same 2-core time:
# `architecture=sldstar ensemble=150x2 trainer.max_epochs=16 optim.lr_step_epochs=10`.
defaults:
  - quickstart
  # one backbone for all parts: 1.7-1.8x less time a step than two networks (two heads against two networks, val of
  # seed 2: 95 / 65 % at 5 cm / 5 deg and 2 cm / 2 deg against 80 / 47.5 %)
  - override /model: sldstar_shared
  # one head for all 300 landmarks: a step costs about 0.75 of two heads', so 36 epochs cost what 28 of two heads
  # did; on the val sessions of seeds 2 and 6 (40 epochs): 1.45 and 1.24 px on visible landmarks against 1.50-1.55
  # and 1.36 px for two heads, at 97.5 / 60 % and 100 / 82.5 % within 5 cm / 5 deg and 2 cm / 2 deg
  - override /ensemble: 300x1
optim:
  lr_step_epochs: 23         # halve once late in the CPU budget, after 0.65 of it (official: every 40 of 200)
trainer:
  max_epochs: 36
  # per job, a guard against a stalled machine, not a budget: 36 epochs take about 25 min here, more while anything
  # else shares the cores. Not in the ensemble key; done.json records a member it stopped, and a rerun with a larger
  # guard trains it on.
  max_time: "00:04:00:00"
# Chosen on the val sessions of two scenes (seeds 1 and 2) over cached detections of the recipe before
# (docs/cpu_training.md): with its 16 epochs' sharper detections a 12 px threshold localizes 2.5-7.5 points more val
# images within 2 cm / 2 deg than the quickstart's 8 px; kept for the two heads. The weights are the paper's v^2 (the
# solver group's): on the val sessions of six seeds with the inlier schedule and the re-triangulated points, v^2
# localizes 95.0 / 72.9 % within 5 cm / 5 deg and 2 cm / 2 deg, as many as v^2.5 and one image more than the v^3
# this recipe used before (docs/results.md, Table 3).
solver:
  ransac_threshold_px: 12
