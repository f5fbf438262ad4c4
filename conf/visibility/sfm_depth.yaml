# The official code's depth + normal procedure (spec section 3), for comparison.
source: sfm_depth
file_suffix: _sfm_depth
params:
  compat: false   # true reproduces the official bugs (zero normal wipes a landmark's visibilities)
