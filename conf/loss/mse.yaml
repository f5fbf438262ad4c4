# @package _global_
# The official loss: summed squared heatmap error on the raw linear output (spec section 6).
optim:
  loss: mse
model:
  output_activation: none
