# python src/train.py [group=option ...] [key=value ...]
# Prepares the scene if needed, trains every member of the ensemble, then evaluates the ensemble on the test split.
defaults:
  - hydra: default    # conf/hydra/default.yaml: run and sweep folders
  - paths: default
  - scene: synthetic
  - visibility: mesh
  # every source's own group config, for the sources computed beside the selected one (prepare.sources), so
  # that a source's labels are the same whichever job computes them
  - visibility@prepare.source_configs.mesh: mesh
  - visibility@prepare.source_configs.sfm_depth: sfm_depth
  - backbone: tf_efficientnet_lite0
  - model: sldstar
  - partition: default
  - ensemble: 30x2
  - data: default
  # official (colour offsets) | sensor (+ exposure error and sensor noise) | colour (+ colour cast) |
  # colour_views (+ colour cast and wider view jitter)
  - augmentation: official
  - optim: official
  - loss: mse            # mse (official) | focal; sets optim.loss and model.output_activation together
  - trainer: cpu
  - logger: wandb
  - solver: prosac
  - _self_
  - experiment: quickstart
  - optional architecture: null
  - optional ablation: null

seed: 0
task: train
evaluate: true          # run the localization evaluation of the whole ensemble after training
eval_split: test
resume: true            # a member with a finished checkpoint is skipped, an interrupted one resumes from last.ckpt
ensemble:                # its size (name, landmarks_per_member, num_members) comes from the ensemble group
  member: null          # null: train every member in this job; k: train member k only (spread over a launcher)
  inference: sequential # sequential (low memory) | batched (all members as one computation)
  # where the localizer takes each landmark's 3D point: sfm (the SfM point the networks were trained on; the paper) |
  # retriangulated (from the ensemble's own detections in the train images, after training; docs/cpu_training.md)
  landmarks: sfm
  runtime: torch        # torch (eager) | onnxruntime | openvino: who runs the networks (exported once per member)
  inference_precision: float32  # float32 | bfloat16 (torch, openvino) | int8 (onnxruntime, openvino); docs/speed.md
prepare:
  sources: [mesh, sfm, sfm_depth]   # visibility sources prepare computes (train needs only visibility.source)
  label_quality: true               # synthetic scenes: precision/recall of each source vs the ground truth
  pictures: true
  # reports/view_coverage.md: each val / test camera's distance to the training cameras, counting those whose
  # optical axis is within this angle (deg) of its own as looking the same way; null: no report
  view_coverage_angle_deg: 30
