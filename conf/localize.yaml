# python src/localize.py run_dir=<training run, localize output or ensemble folder> [solver.weight_exponent=...]
# Evaluates a trained ensemble on a split; heatmap detections are cached so solver-only sweeps skip the networks.
#
# One run, one answer: every key below marked ??? is taken from the folder evaluated (its evaluation.json, the
# settings that folder was evaluated with; sldstar.localization.settings), so `localize.py run_dir=<run>` gives
# the metrics.json the run gave. What you set on the command line replaces the run's value of that key only
# (solver.window=5, split=val, inference=batched, max_images=10); choosing a solver group (solver=official,
# solver=prosac) replaces the run's whole solver settings by that group's, and keys set after it apply on top.
defaults:
  - hydra: default    # conf/hydra/default.yaml: run and sweep folders
  - paths: default
  - logger: csv
  - _self_
  - solver: null          # null: the run's own solver settings; or a group of conf/solver
run_dir: ???
split: ???              # test | val | train
inference: ???          # sequential | batched
max_images: ???         # null: every image of the split
landmarks: ???          # sfm (the points the networks were trained on) | retriangulated (from the ensemble's detections)
solver:                 # the keys of conf/solver/prosac.yaml (tests/test_evaluation_settings.py keeps them equal)
  detection_threshold: ???
  detection_method: ???
  window: ???
  refine_scales: ???
  candidate_scales: ???
  method: ???
  weight_exponent: ???
  ransac_threshold_px: ???
  ransac_threshold_deg: ???
  ransac_iterations: ???
  confidence: ???
  ransac_samplers: ???
  ransac_local_optimization: ???
  refine: ???
  refine_loss: ???
  refine_scale_px: ???
  refine_iterations: ???
  refine_threshold_factors: ???
  min_detections: ???
  seed: ???
  official_iterations: ???
  official_cos_tolerance: ???
  official_huber_scale: ???
device: auto            # auto: cuda if available, else cpu (not a setting of the result)
runtime: torch          # torch (eager) | onnxruntime | openvino: who runs the networks (CPU; each member exported
                        # once, docs/speed.md); like device, an execution choice, not a setting of the run
inference_precision: float32  # float32 | bfloat16 (torch, openvino) | int8 (onnxruntime, openvino)
task: localize
