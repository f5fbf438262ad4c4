# The official code's depth + normal procedure (utils/generate_visibility_depth_normal.py), for comparison.
source: sfm_depth
file_suffix: _sfm_depth
params:
  compat: false   # true reproduces the official bugs (zero normal wipes a landmark's visibilities, 704-vs-720 K)
  # Constants (sldstar.visibility.sfm_depth.SfmDepthConfig): 0.3 m < z < 15 m, relative depth difference < 30 %,
  # a 100 x 100 px window plane fit for the normal, kept iff normal . (point -> camera) < -0.2.
