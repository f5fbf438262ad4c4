# Visibility shipped with a downloaded Indoor-6 scene (landmarks/visibility-1000v10_depth_normal.txt).
source: file
file_suffix: _depth_normal
landmark_file: landmarks-1000v10.txt
visibility_file: visibility-1000v10_depth_normal.txt
params: {}
