# The official 3dv24 inference (inference.py + utils/pnp.py): zero below 0.3 then square, global centroid, weights v^2,
# 125 P3P RANSAC hypotheses with exp(w)*U sampling, bearing tolerance 1e-3, Huber refinement (f_scale 1e-3).
defaults:
  - prosac
  - _self_
detection_method: global_centroid
method: official
