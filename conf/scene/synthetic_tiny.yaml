# A very small synthetic scene for tests and smoke runs (seconds to generate, oracle-free real SfM).
defaults:
  - synthetic
  - _self_
name: synthetic_tiny
num_landmarks: 60
generator: {}
selection:
  min_track_length: 3
  initial_radius: 0.5
alignment:
  min_point_track_length: 3
  min_points_per_image: 10
