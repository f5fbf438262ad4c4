# @package _global_
# The public SLD of the official code's branch main (the paper's Table 4 row "SLD (public, 300)", 44.9 %): SLD*'s
# EfficientNet-Lite0 network at 4x output stride, trained and evaluated with that branch's recipe. The keys below
# are applied after the experiment, so every experiment (the CPU quickstart too) evaluates it this way.
defaults:
  - override /model: sld_public
  - override /backbone: tf_efficientnet_lite0
data:
  positives: 8           # main's Indoor6Patches: 8 positive + 8 random patches per item (3dv24: 4 + 4)
  randoms: 8             # patch size 24 * ds = 96 px and sigma 20 / ds = 5 cells: the data group's defaults at ds 4
  sigma: null            # 20 / ds, whatever Gaussian the experiment gives SLD*
solver:
  detection_threshold: 0.1          # raw peak > 0.1 (after clipping negatives)
  detection_method: square_window   # compute_2d3d: P = min(1 + 2 * distance to the nearest border, 1 + 64 // ds)
  window: 17                        # 1 + 64 // 4
  weight_exponent: 1.0              # weights v (3dv24: v^2)
  method: official                  # P3P RANSAC + bearing refinement, as 3dv24 ...
  official_iterations: 10           # ... with main's 10 iterations (3dv24: 125)
