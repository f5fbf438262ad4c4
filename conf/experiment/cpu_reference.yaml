# @package _global_
# The configuration whose accuracy we track on CPU: the quickstart (640x352, 64 px patches, ImageNet-initialised
# EfficientNet-Lite0 with the cheaper stride surgery, the focal loss, 1-cell heatmaps, quadratic sub-pixel peaks,
# 1000 landmarks as one head on the backbone, validated every other epoch, the colour cast and the wider view jitter)
# trained for 34 epochs instead of 20, the learning rate halved after 22: 12-13 minutes on this project's faster
# 2-core host, 21-33 on the slower (from an empty scene folder; docs/cpu_training.md).
# Each value was chosen on the val sessions; the overrides that give the recipes before are in docs/cpu_training.md
# (one head of 300 and two heads of 150 at its top; two independent networks in "The recipe before: two independent
# networks").
defaults:
  # one head of 1000 landmarks on the shared backbone (model=sldstar_shared, ensemble=1000x1) comes with the quickstart,
  # chosen for this experiment first: one backbone for all parts costs 1.7-1.8x less time a step than two networks
  # (two heads against two networks, val of seed 2: 95 / 65 % at 5 cm / 5 deg and 2 cm / 2 deg against 80 / 47.5 %);
  # one head for 1000 landmarks against 600, with the refinement across input scales, on the far val sessions of
  # seeds 9 and 8 (four trainings) 290 / 377.5 summed points within 2 cm / 2 deg and 5 cm / 5 deg against 260 / 367.5:
  # views the training walk lacks see few of 600 (docs/cpu_training.md, "1000 landmarks with the refinement").
  # augmentation=colour_views (the colour cast and the wider view jitter) likewise: on four far val sessions (seeds
  # 9, 8, 14, 15) 325 / 382.5 summed points within 2 cm / 2 deg and 5 cm / 5 deg against 312.5 / 375 with the
  # official jitter (docs/cpu_training.md, "The view jitter with 1000 landmarks")
  - quickstart
optim:
  lr_step_epochs: 22         # halve once late in the CPU budget, after 0.65 of it (official: every 40 of 200)
trainer:
  max_epochs: 34
  # validated every other epoch as the quickstart (16 val images, about 5 s): the best epoch of every cpu_reference
  # training so far was one of the last 9, so best.ckpt still comes from the even epochs at the end (last.ckpt is
  # saved every epoch). With the 34 epochs the job from an empty scene folder fits 30 minutes at a host's usual
  # speed, not in a slow spell (seed 22: 33.4 min at 1.0-1.6 steps a second).
  # per job, a guard against a stalled machine, not a budget: 34 epochs take about 25 min here, more while anything
  # else shares the cores. Not in the ensemble key; done.json records a member it stopped, and a rerun with a larger
  # guard trains it on.
  max_time: "00:04:00:00"
# Chosen on the val sessions of two scenes (seeds 1 and 2) over cached detections of the recipe before
# (docs/cpu_training.md): with its 16 epochs' sharper detections a 12 px threshold localizes 2.5-7.5 points more val
# images within 2 cm / 2 deg than the quickstart's 8 px; kept for the heads since. The weights are the paper's v^2
# (the solver group's): on the val sessions of six seeds with the inlier schedule and the re-triangulated points,
# v^2 localizes 95.0 / 72.9 % within 5 cm / 5 deg and 2 cm / 2 deg, as many as v^2.5 and one image more than the
# v^3 this recipe used before (docs/results.md, Table 3).
solver:
  ransac_threshold_px: 12
  # Huber corner of the weighted refinement at 1 px instead of the solver group's 2: chosen with the refined
  # detections on the far val sessions of seeds 9 and 8 and the default ones of 10, 11, 12, by one image
  # (docs/cpu_training.md, "1000 landmarks with the refinement")
  refine_scale_px: 1.0
  # refine_scales: [1.25, 1.5] comes with the quickstart's settings (chosen on cpu_reference's val sessions, there)
