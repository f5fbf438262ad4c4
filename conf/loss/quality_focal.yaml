# @package _global_
# The quality focal loss of Generalized Focal Loss (Li et al., NeurIPS 2020) on sigmoid heatmaps, with the Gaussian
# target as a soft label (not official): it learns as fast as the focal loss and keeps the Gaussian's shape, so the
# window mean at the peak finds the landmark to a fraction of a heatmap cell.
optim:
  loss: quality_focal
model:
  output_activation: sigmoid
