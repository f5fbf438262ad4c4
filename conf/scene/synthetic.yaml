# The embedded default: a generated multi-room scene written in the exact Indoor-6 layout.
kind: synthetic
root: ${paths.data_dir}
name: synthetic
image_downsample: 1          # 640x360 -> 640x352 (Indoor-6 resize rule: multiples of 32)
num_landmarks: 1000          # size of the ordered landmark set (Indoor-6's too); ensembles use its first a*b landmarks
landmark_tag: s              # file names: landmarks-<N><tag>.txt (a config hash is appended, see prepare)
generator: {}                # SyntheticSceneConfig fields (sldstar.scene.synthetic); {} = its defaults
# Scene-scale preparation constants (the synthetic rooms are a few metres across, Indoor-6 scenes tens).
selection:
  min_track_length: 6
  max_depth_mean: 6.0
  min_angular_span: 0.15
  initial_radius: 1.0
  radius_decay: 0.5
  compat_angular_span: false
  coverage_target: null        # K: order the landmarks so that each prefix covers the images evenly (not official; lost on val, docs/cpu_training.md)
alignment:
  min_point_track_length: 6   # paper: 50 on Indoor-6 (thousands of images); our scene has ~200 train images
  min_points_per_image: 20
  # Paper: 5 cm for DPT depth on Indoor-6. The generator's monocular depth carries a 2 % smooth error, i.e. a
  # 4-6 cm mean residual at 2-3 m after alignment: 8 cm keeps ~97 % of the images and prunes the bad ones.
  max_mean_residual_m: 0.08
tsdf:
  voxel_size: 0.02
  sdf_trunc: 0.08
  depth_max: 6.0
