# A very small synthetic scene for tests and smoke runs (seconds to generate). Its SfM is the ORACLE mode
# (points sampled on the true mesh), which is for unit tests only; the default scene uses real SfM.
defaults:
  - synthetic
  - _self_
name: synthetic_tiny
num_landmarks: 80
generator:
  num_rooms: 1
  furniture_per_room: [2, 3]
  texels_per_metre: 60
  width: 160
  height: 120
  num_train_sessions: 2
  num_val_sessions: 1
  num_test_sessions: 1
  images_per_train_session: 10
  images_per_eval_session: 4
  sfm: oracle
  oracle_num_points: 3000
selection:
  min_track_length: 3
  min_angular_span: 0.05
  initial_radius: 0.5
alignment:
  min_point_track_length: 3
  min_points_per_image: 10
tsdf:
  voxel_size: 0.04
  sdf_trunc: 0.16
