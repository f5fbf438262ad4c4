# The Hydra settings of every entry point (train.yaml, prepare.yaml and localize.yaml select it with `- hydra: default`).
job:
  chdir: false            # stay in the launch directory: relative paths (data/, outputs/) mean what they say
  config:
    override_dirname:
      # Overrides left out of a sweep job's folder name: where things are stored, which member a job trains, how it
      # is logged or shown, and the folders themselves (a path would also nest the job folder). Not every entry
      # point has every key (run_dir is localize's, ensemble.member train's); a key a job does not have is never
      # in its overrides.
      exclude_keys: [ensemble.member, logger, logger.save_dir, logger.experiment, logger.tracking_uri,
                     trainer.enable_progress_bar, paths.data_dir, paths.models_dir, paths.cache_dir, run_dir,
                     hydra.sweep.dir, hydra.run.dir]
run:
  dir: outputs/${task}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: multirun/${task}/${now:%Y-%m-%d_%H-%M-%S.%f}
  # <num>_<overrides>, cut and hashed where too long for a folder name (sldstar.pipelines.job_dirs)
  subdir: ${job_dir_name:${hydra.job.num},${hydra.job.override_dirname}}
