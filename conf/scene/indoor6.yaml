# A downloaded Indoor-6 scene, read unchanged:
#   <root>/<name>/images/*.color.jpg, *.pose.txt, *.intrinsics.txt, train_test_val.pkl, landmarks/, depth/
#   <root>/indoor6-colmap/<name>-tr/sparse/0/
kind: indoor6
root: ${paths.data_dir}/indoor6
name: scene6
image_downsample: 2          # 1280x720 -> 640x352, as the official code
num_landmarks: 1000
landmark_tag: v
# Official constants (utils/landmark_selection.py; docs/official_code.md §2-3).
selection:
  min_track_length: 25
  max_depth_mean: 10.0
  min_angular_span: 0.3
  initial_radius: 5.0
  radius_decay: 0.5
  compat_angular_span: false
  coverage_target: null        # K: order the landmarks so that each prefix covers the images evenly (not official; lost on val, docs/cpu_training.md)
alignment:
  min_point_track_length: 50
  min_points_per_image: 20
  max_mean_residual_m: 0.05
tsdf:
  voxel_size: 0.03
  sdf_trunc: 0.12
  depth_max: 10.0
