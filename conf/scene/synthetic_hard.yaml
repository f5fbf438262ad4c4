# The default synthetic scene with the difficulties of Indoor-6 (issue 17; measured in docs/baseline.md): sessions
# under very different light, camera effects, less texture and furniture that moves. Each difficulty is one
# generator option (sldstar.scene.synthetic.SyntheticSceneConfig, all off in scene=synthetic), so that its
# effect can be measured alone: python src/baseline.py scene=synthetic +scene.generator.<option>=<value>.
defaults:
  - synthetic
  - _self_
name: synthetic_hard
generator:
  # light
  windows_per_room: 1            # daylight: sun patches and hard shadows that move between sessions
  lamps_off_probability: 0.5     # training / validation sessions with every ceiling lamp off
  test_light_scale: 0.05         # the test session is a dim evening session (no daylight); measured: 0.15 -> 0.875 / 0.95
                                 # recall at 5 cm / 5 deg on seeds 0 / 1, 0.07 -> 0.80 / 0.90, 0.05 -> 0.55 / 0.80 (docs/baseline.md)
  # camera
  auto_exposure: true
  sensor_photons: 2000           # Poisson-Gaussian noise, growing as the light falls
  read_noise_electrons: 3.0
  motion_blur_px: 3.0
  defocus_px: 1.5
  jpeg_quality: 75
  # texture
  plain_wall_fraction: 0.5       # plain painted walls and ceilings
  poster_density: 0.5
  repeated_furniture: 0.5
  moved_objects_per_session: 2
