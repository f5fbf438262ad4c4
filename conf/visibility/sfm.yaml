# The old labels: a landmark is visible only in the train images whose SfM track contains it.
source: sfm
file_suffix: _sfm
params: {}
