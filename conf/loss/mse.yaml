# @package _global_
# The official loss: summed squared heatmap error on the raw linear output (official train.py, train_patches).
optim:
  loss: mse
model:
  output_activation: none
