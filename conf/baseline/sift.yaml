# SIFT baseline settings (sldstar.pipelines.baseline). hloc's defaults where hloc has one.
num_threads: -1              # COLMAP threads for the map (-1: all cores); queries run on num_threads too
features:                    # COLMAP SIFT, map and queries alike (the generator's SfM uses the same)
  max_num_features: 4096
  first_octave: -1           # COLMAP's default: the image is upsampled once (more, smaller features)
map:                         # matching + triangulation of the train images with their known poses
  num_neighbors: 15          # pairs: each train image with its 15 nearest cameras ...
  max_view_angle_deg: 60.0   # ... looking within 60 deg of it
  max_epipolar_error_px: 4.0
  min_track_length: 2
retrieval:                   # bag of SIFT words (tf-idf, cosine); NetVLAD needs weights we cannot fetch
  vocabulary_size: 256
  sample_descriptors: 50000  # k-means on this many random train descriptors
  kmeans_iterations: 10
  seed: 0
  top_k: 30                  # train images matched per query (the issue's independent pipeline: 30)
matching:
  ratio: 0.8                 # Lowe's ratio test on descriptor distances
  mutual: true
pnp:
  max_error_px: 12.0         # COLMAP / hloc default RANSAC threshold
  min_num_inliers: 12        # fewer inliers count as a failure
  seed: 0
