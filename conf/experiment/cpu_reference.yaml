# @package _global_
# The configuration whose accuracy we track on CPU: the quickstart's setup (640x352, 300 landmarks as 150 x 2,
# 64 px patches, the cheaper stride surgery, the focal loss) trained for 30 epochs, about an hour on 2 cores.
# With the official summed MSE a detector trained from scratch here still predicts all-zero heatmaps after 660
# steps; with the focal loss it detects landmarks after 60 (docs/cpu_training.md).
defaults:
  - quickstart
optim:
  lr_step_epochs: 12         # halve the learning rate twice within the CPU budget (official: every 40 of 200)
trainer:
  max_epochs: 30
  # per member, a guard against a stalled machine, not a budget: 30 epochs take 24-35 min here for SLD* (20 to 300
  # landmarks) and about 2 h for SLD (ResNet-18 at 1/4, 4.2 s a step against 0.85), more while anything else
  # shares the cores. Not in the ensemble key; done.json records a member it stopped, and a rerun with a larger
  # guard trains it on.
  max_time: "00:04:00:00"
