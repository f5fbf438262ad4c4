# @package _global_
# The paper's a x b ensemble on 2 CPU cores (the quickstart until 2026-12-25): the synthetic scene, two independent
# SLD* networks of 500 landmarks (its ordered set of 1000, scene.num_landmarks) at 640x352, 8 epochs each, with the
# colour cast and the wider view jitter (augmentation=colour_views). Every CPU setting below is shared by the CPU
# experiments: `experiment=quickstart` (the default) trains the same 1000 landmarks as one head of the shared
# backbone for 20 epochs, `experiment=cpu_reference` for 34. The quick variants of the paper's ablations
# (`ablation=partition`, `ensemble`, `capacity`, `visibility`, `weight_exponent`, `architecture`) train independent
# networks on this experiment, as the paper's ensembles are. Per training step the cost hardly depends on the image
# size or on the number of landmarks (the network sees 64 px patches), so the CPU experiments keep the full
# resolution that localization needs and all 1000 landmarks, and save time on epochs instead.
defaults:
  - override /scene: synthetic
  # two networks of 500 and the cast with the wider jitter, against two of 150 with the official jitter: on the far val
  # sessions of seeds 9, 8, 14, 15 (one training each) 92.5 / 197.5 / 320 summed points within 1 / 2 / 5 cm-deg
  # against 42.5 / 127.5 / 275, the cast and jitter alone 30 / 167.5 / 320; 5 % more time a job
  # (docs/cpu_training.md, "The quickstart")
  - override /ensemble: 500x2
  - override /augmentation: colour_views
  - override /trainer: cpu
  - override /loss: focal     # the official summed MSE, ImageNet weights and all, detects 0.4 % of val landmarks after 300 steps (docs/cpu_training.md)
scene:
  image_downsample: 1        # 640x360 -> 640x352
backbone:
  stride_mode: surgery_late  # same parameters as the official surgery, 35 % fewer multiply-adds
trainer:
  max_epochs: 8
  # float32: at 32 patches of 64 px bf16-mixed measures no faster here (bench_training, benchmarks/README.md), and every
  # accuracy figure of the CPU experiments was measured in float32
  precision: 32-true
# Chosen on the val session for these CPU-trained focal detectors (docs/cpu_training.md): val recall at
# 5 cm / 5 deg 67.5 % against 2.5 % with the solver group's paper values (17-cell window, 4 px RANSAC threshold).
ensemble:
  # each landmark's point re-triangulated from the trained ensemble's detections in the train images (about 2 min of
  # network time here): val of seeds 0 / 2 / 3 / 4 (cpu_reference) at 2 cm / 2 deg 74.4 % against 65.6 % on the SfM
  # points, seed 0's quickstart 52.5 against 42.5 % (docs/cpu_training.md)
  landmarks: retriangulated
solver:
  detection_method: quadratic  # log-odds parabola vertex: 1.71 px against 1.94 for the 5-cell window (val, same member)
  window: 5
  ransac_threshold_px: 8
  # The networks also run on the query stretched by 1.25 and 1.5 (800 x 440, 960 x 528); the native input decides
  # what is detected, the other two refine each position (sldstar.localization.detections; the re-triangulation stays
  # at the native input). Chosen on the far val sessions of seeds 9 and 8 (cpu_reference's ensembles) over three other
  # sets of scales and two other ways to merge them; on the default val sessions the pixel error of visible landmarks
  # falls by 0.3-0.5 px everywhere and 2 cm / 2 deg gains 15 points over cpu_reference's seeds 10, 9, 8 and 15 over
  # this experiment's seeds 10 and 9, 5 cm / 5 deg holding or rising; 5-9 times the network time per query image
  # (docs/cpu_training.md, "Refinement across input scales" and "The quickstart")
  refine_scales: [1.25, 1.5]
data:
  # heatmap Gaussian of 1 cell (8 px) instead of the official 2.5: sharper peaks, measured on val (one member,
  # 16 epochs): median angular error 0.24 deg against 0.29, sub-pixel error 1.7 px against 2.1 (docs/cpu_training.md)
  sigma: 1.0
  patch_size: 64
  batch_size: 4
  num_workers: 1
  val_max_images: 16
