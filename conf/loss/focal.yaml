# @package _global_
# CenterNet's penalty-reduced focal loss on sigmoid heatmaps (not official). It trains from scratch far faster
# than the summed MSE, which on the CPU stays at all-zero heatmaps (docs/cpu_training.md).
optim:
  loss: focal
model:
  output_activation: sigmoid
