# A scene you imported from your own COLMAP model with `python -m sldstar.scene.importer`
# (it writes the Indoor-6 layout under <root>/<name>).
defaults:
  - indoor6
  - _self_
kind: imported
root: ${paths.data_dir}
name: my_scene
image_downsample: 1
num_landmarks: 600
