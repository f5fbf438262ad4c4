"""Every ablation preset composes into the intended jobs (the paper's grids), and every job's config composes."""

import itertools
import re

import pytest
from conftest import CONF
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from sldstar.pipelines.report import _sweep_values

EXPECTED = {
    "partition": {"partition": ["default", "random", "kmeans", "fps"]},
    "ensemble": {"ensemble": ["60x1", "20x1", "20x2", "20x3", "20x4"]},
    "ensemble_paper": {"ensemble": ["200x1", "300x1", "100x3", "100x4", "125x6", "125x8", "125x12"]},
    "capacity": {"ensemble": ["20x1", "40x1", "60x1", "80x1"]},
    "capacity_paper": {"ensemble": ["100x1", "200x1", "300x1", "400x1"]},
    "visibility": {"visibility": ["mesh", "sfm", "sfm_depth"]},
    "weight_exponent": {"solver.weight_exponent": ["0", "1", "1.5", "2", "2.5"]},
    "architecture": {"architecture": ["sld_public", "sldstar"]},
}
EXPECTED["partition_paper"] = EXPECTED["partition"]
EXPECTED["visibility_paper"] = EXPECTED["visibility"]
EXPECTED["weight_exponent_paper"] = EXPECTED["weight_exponent"]
EXPECTED["architecture_paper"] = EXPECTED["architecture"]


def _compose(overrides, hydra_cfg=False):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="train", overrides=overrides, return_hydra_config=hydra_cfg)


def test_every_preset_is_covered():
    presets = {p.stem for p in (CONF / "ablation").glob("*.yaml")}
    assert presets == set(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_preset_jobs(name):
    cfg = _compose([f"ablation={name}"], hydra_cfg=True)
    assert cfg.hydra.mode.name == "MULTIRUN"
    params = {k: _sweep_values(v) for k, v in cfg.hydra.sweeper.params.items()}
    assert params == EXPECTED[name]
    paper = name.endswith("_paper")
    for combo in itertools.product(*[[f"{k}={v}" for v in vals] for k, vals in params.items()]):
        job = _compose([f"ablation={name}", *combo])
        assert job.scene.kind == ("indoor6" if paper else "synthetic")
        if not paper:  # experiment=cpu_ensemble: independent networks of 8 epochs, not the quickstart's shared head
            assert "num_heads" not in job.model and job.trainer.max_epochs == 8, combo
        key, value = combo[0].split("=")
        if key == "ensemble":
            a, b = (int(x) for x in value.split("x"))
            assert (job.ensemble.landmarks_per_member, job.ensemble.num_members) == (a, b)
        if key == "architecture":
            assert job.model.architecture == value and job.backbone.name == "tf_efficientnet_lite0"
            assert job.model.output_stride == (4 if value == "sld_public" else 8)
            # equal landmarks in one network: the paper's 300 x 1, and 60 x 1 (scaled by 5) for the quick variant
            assert job.ensemble.name == ("300x1" if paper else "60x1")
            if value == "sld_public":
                assert_public_sld_recipe(job)


def assert_public_sld_recipe(job):
    """The public SLD as branch main codes it (docs/official_code.md §6, §8, §9): 8 + 8 patches of 24 * ds px,
    sigma 20 / ds, raw peak > 0.1, the square window of 1 + 64 // ds cells, weights v, 10 P3P RANSAC iterations."""
    ds = job.model.output_stride
    assert (job.data.positives, job.data.randoms, job.data.sigma) == (8, 8, None)  # None: 20 / ds
    assert job.data.patch_size in (24 * ds, 64)  # 64: the quickstart's CPU patches
    s = job.solver
    assert (s.detection_threshold, s.detection_method, s.window) == (0.1, "square_window", 1 + 64 // ds)
    assert (s.weight_exponent, s.method, s.official_iterations) == (1.0, "official", 10)


def test_public_sld_option_on_any_experiment():
    """architecture=sld_public gives main's recipe whatever the experiment sets (the quickstart's 5-cell window
    and 8 px threshold are SLD*'s CPU choices); the ResNet-18 SLD stays an option."""
    for experiment in ("quickstart", "cpu_ensemble", "cpu_reference", "indoor6_sldstar"):
        assert_public_sld_recipe(_compose([f"experiment={experiment}", "architecture=sld_public"]))
    sld = _compose(["architecture=sld"])
    assert (sld.model.architecture, sld.backbone.name) == ("sld", "resnet18")


# Every constant of the official 3dv24 training recipe (microsoft/SceneLandmarkLocalization: run_training.py,
# main.py, train.py's train_patches, dataloader/indoor6.py's Indoor6Patches, models/efficientnet_sld.py), as the
# resolved key of experiment=indoor6_sldstar that carries it; docs/official_code.md describes each.
OFFICIAL_RECIPE = {
    "scene.kind": "indoor6", "scene.image_downsample": 2, "scene.num_landmarks": 1000,
    "ensemble.landmarks_per_member": 125, "ensemble.num_members": 8, "partition.criterion": "default",
    "backbone.name": "tf_efficientnet_lite0", "backbone.pretrained": "imagenet", "backbone.stride_mode": "surgery",
    "model.architecture": "sldstar", "model.output_stride": 8, "model.branch_channels": 80,
    "model.dilations": [1, 2, 3, 4], "model.normalize_input": "none", "model.output_activation": "none",
    "optim.loss": "mse", "optim.loss_reduction": "sum", "optim.lr": 1e-3, "optim.betas": [0.9, 0.999],
    "optim.eps": 1e-4, "optim.weight_decay": 0.01, "optim.lr_step_epochs": 40, "optim.lr_gamma": 0.5,
    "optim.min_lr": 5e-5, "optim.grad_spike_threshold": 1e4,
    "data.patch_size": 96, "data.positives": 4, "data.randoms": 4, "data.batch_size": 8, "data.augment": True,
    "data.rotation_range": 0.1, "data.focal_range": [0.9, 1.1], "data.max_outside": 0.25, "data.photometric": True,
    "data.sigma": None, "data.val_max_images": None,
    "trainer.max_epochs": 200, "trainer.precision": "32-true",
}


def test_paper_experiment_is_the_official_recipe_in_every_constant():
    from omegaconf import OmegaConf

    cfg = _compose(["experiment=indoor6_sldstar"])
    resolved = {key: OmegaConf.to_container(OmegaConf.create({"v": OmegaConf.select(cfg, key)}))["v"]
                for key in OFFICIAL_RECIPE}
    assert resolved == OFFICIAL_RECIPE


def test_an_experiment_on_the_command_line_replaces_the_quick_presets_own():
    """`ablation=partition experiment=cpu_reference ensemble=500x2`: the criteria compared on cpu_reference's heads."""
    job = _compose(["ablation=partition", "experiment=cpu_reference", "ensemble=500x2"])
    assert (job.model.architecture, job.model.num_heads, job.trainer.max_epochs) == ("sldstar_shared", 2, 34)


def test_a_partition_criterion_on_one_part_is_flagged(caplog):
    """`python src/train.py partition=kmeans` on the quickstart's 1000 x 1 changes nothing: the job says so."""
    from sldstar.pipelines.train import warn_if_one_part

    caplog.set_level("WARNING", logger="sldstar")
    quick = _compose(["partition=kmeans"])
    warn_if_one_part(quick.partition.criterion, quick.ensemble.num_members, quick.ensemble.name)
    assert "partition=kmeans on ensemble 1000x1, one part" in caplog.text
    caplog.clear()
    for overrides in (["ablation=partition", "partition=kmeans"], []):  # several parts, or the default criterion
        job = _compose(overrides)
        warn_if_one_part(job.partition.criterion, job.ensemble.num_members, job.ensemble.name)
    assert caplog.text == ""


@pytest.mark.parametrize("experiment", ["quickstart", "cpu_ensemble", "cpu_reference", "indoor6_sldstar"])
def test_every_experiment_starts_from_the_imagenet_weights(experiment):
    cfg = _compose([f"experiment={experiment}"])
    assert cfg.backbone.pretrained == "imagenet" and cfg.backbone.name == "tf_efficientnet_lite0"


def test_unknown_option_is_a_clear_error():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="partition"):
        _compose(["partition=spectral"])


@pytest.mark.parametrize(("entry", "overrides"), [("train", []), ("prepare", []), ("localize", ["run_dir=x"])])
def test_every_entry_point_has_the_shared_run_and_sweep_folders(entry, overrides):
    """conf/hydra/default.yaml is the one Hydra block of train, prepare and localize: their run and sweep folders,
    and the keys that stay out of a sweep job's folder name (where things are stored, which member, which logger)."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        hydra = compose(config_name=entry, overrides=overrides, return_hydra_config=True).hydra
    raw = OmegaConf.to_container(hydra, resolve=False)
    assert raw["job"]["chdir"] is False
    assert raw["run"]["dir"] == "outputs/${task}/${now:%Y-%m-%d_%H-%M-%S}"
    assert raw["sweep"] == {"dir": "multirun/${task}/${now:%Y-%m-%d_%H-%M-%S.%f}",
                            "subdir": "${job_dir_name:${hydra.job.num},${hydra.job.override_dirname}}"}
    assert re.fullmatch(rf"outputs/{entry}/\d{{4}}-\d\d-\d\d_\d\d-\d\d-\d\d", hydra.run.dir)
    assert {"ensemble.member", "logger", "logger.save_dir", "logger.experiment", "logger.tracking_uri",
            "trainer.enable_progress_bar", "paths.data_dir", "paths.models_dir", "paths.cache_dir",
            "run_dir"} <= set(hydra.job.config.override_dirname.exclude_keys)


def test_a_sweep_job_folder_name_fits_a_file_system_and_stays_unique():
    from sldstar.pipelines.job_dirs import MAX_JOB_DIR_NAME, job_dir_name

    assert job_dir_name(3, "partition=kmeans") == "3_partition=kmeans"
    long = ",".join(f"data.key_{i}=value_{i}" for i in range(30))
    a, b = job_dir_name(0, long + ",solver.weight_exponent=0"), job_dir_name(0, long + ",solver.weight_exponent=1")
    assert len(a.encode()) <= MAX_JOB_DIR_NAME and len(b.encode()) <= MAX_JOB_DIR_NAME and a != b
    assert a.startswith("0_data.key_0=value_0,")
    # the Hydra block of every entry point names its sweep folders with it
    subdir = OmegaConf.to_container(OmegaConf.load(CONF / "hydra" / "default.yaml"))["sweep"]["subdir"]
    job = OmegaConf.create({"hydra": {"job": {"num": 7, "override_dirname": long}, "sweep": {"subdir": subdir}}})
    assert job.hydra.sweep.subdir == job_dir_name(7, long) != f"7_{long}"


def test_colour_augmentation_group_keys_only_the_cast():
    from sldstar.pipelines.members import data_key

    official = _compose(["experiment=cpu_reference", "augmentation=official"])
    colour = _compose(["experiment=cpu_reference", "augmentation=colour"])
    assert official.data.colour_stops == 0 and colour.data.colour_stops > 0 and colour.data.photometric
    assert "colour_stops" not in data_key(official.data)
    assert {k: v for k, v in data_key(colour.data).items() if k != "colour_stops"} == data_key(official.data)
    assert data_key(colour.data)["colour_stops"] == colour.data.colour_stops


def test_colour_views_is_the_cast_plus_the_wider_jitter():
    from sldstar.pipelines.members import data_key

    official = _compose(["experiment=cpu_reference", "augmentation=official"])
    both = _compose(["experiment=cpu_reference", "augmentation=colour_views"])
    by_keys = _compose(["experiment=cpu_reference", "augmentation=colour", "data.rotation_range=0.3",
                        "data.focal_range=[0.75,1.33]"])
    assert both.data.colour_stops == _compose(["augmentation=colour"]).data.colour_stops > 0
    assert both.data.rotation_range == 0.3 > official.data.rotation_range
    assert list(both.data.focal_range) == [0.75, 1.33] and list(official.data.focal_range) == [0.9, 1.1]
    # the members trained by the keys (docs/cpu_training.md's trials) are the option's: one member key
    assert data_key(both.data) == data_key(by_keys.data) != data_key(official.data)
    changed = {k for k in data_key(both.data) if data_key(both.data)[k] != data_key(official.data).get(k)}
    assert changed == {"colour_stops", "rotation_range", "focal_range"}


def test_sensor_augmentation_group_sets_the_jitter_and_keys_only_what_it_changes():
    from sldstar.pipelines.members import data_key

    official = _compose(["experiment=cpu_reference", "augmentation=official"])
    sensor = _compose(["experiment=cpu_reference", "augmentation=sensor"])
    assert official.data.exposure_stops == 0 and official.data.noise_std == 0
    assert sensor.data.exposure_stops > 0 and sensor.data.noise_std > 0 and sensor.data.photometric
    # off, the new keys stay out of the member key (maps trained before them keep their folders); on, they count
    assert "exposure_stops" not in data_key(official.data) and "noise_std" not in data_key(official.data)
    assert data_key(sensor.data)["noise_std"] == sensor.data.noise_std
    assert {k: v for k, v in data_key(sensor.data).items() if k not in ("exposure_stops", "noise_std")} == \
        data_key(official.data)
