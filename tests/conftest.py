"""Shared fixtures: a tiny synthetic scene (oracle SfM, for unit tests only) composed from the Hydra configs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

CONF = Path(__file__).resolve().parents[1] / "conf"
os.environ.setdefault("WANDB_MODE", "offline")


def compose_config(name: str, overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="session")
def tiny_overrides(data_dir) -> list[str]:
    return [f"paths.data_dir={data_dir}", "scene=synthetic_tiny", "logger=csv", "prepare.pictures=true"]


@pytest.fixture(scope="session")
def tiny_prepared(tiny_overrides):
    from sldstar.pipelines.prepare import prepare_from_config

    cfg = compose_config("prepare", tiny_overrides[:2])
    return prepare_from_config(cfg)


@pytest.fixture(scope="session")
def trained(tiny_prepared, tiny_overrides, tmp_path_factory):
    """A tiny ensemble (20 x 2, one fast_dev_run step per member) trained and evaluated by ``train.run``:
    (config, recall, run folder). Its detection threshold is 0, so that the barely trained networks detect every
    landmark and its evaluation exercises the solver."""
    from sldstar.pipelines.train import run

    run_dir = tmp_path_factory.mktemp("run")
    old = os.getcwd()
    os.chdir(run_dir)  # without Hydra the run directory is the working directory

    overrides = [*tiny_overrides, "ensemble=20x2", "trainer=debug", "data.patch_size=32", "data.batch_size=2",
                 "data.num_workers=0", "data.val_max_images=2", "scene.image_downsample=1",
                 "solver.detection_threshold=0.0"]
    try:
        cfg = compose_config("train", overrides)
        recall = run(cfg)
    finally:
        os.chdir(old)
    return cfg, recall, run_dir


def official_efficientnet_sld(num_landmarks: int):
    """The official EfficientNetSLD at ds = 8 (branch 3dv24, ``models/efficientlitesld.py``), rebuilt from its
    module layout: timm's full tf_efficientnet_lite0 grouped into layer1..4 (layer1.2 is geffnet's separate
    ReLU6, here folded into timm's bn1), the stride of layer2[0][0] and layer3[0][0] ``conv_dw`` set to 1, and the
    aspp_d1..d4 head. Its ``state_dict()`` is a checkpoint in the official key layout; it takes [0, 1] images.
    Random weights (seed them), with non-trivial BN statistics so that a swapped BN would show."""
    import timm  # only the tests that rebuild the official network need it
    import torch
    from torch import nn

    effnet = timm.create_model("tf_efficientnet_lite0")
    official = nn.Module()
    official.pretrained = nn.Module()
    official.pretrained.layer1 = nn.Sequential(effnet.conv_stem, effnet.bn1, nn.Identity(), *effnet.blocks[0:2])
    official.pretrained.layer2 = nn.Sequential(*effnet.blocks[2:3])
    official.pretrained.layer3 = nn.Sequential(*effnet.blocks[3:5])
    official.pretrained.layer4 = nn.Sequential(*effnet.blocks[5:7])
    official.pretrained.layer2[0][0].conv_dw.stride = (1, 1)
    official.pretrained.layer3[0][0].conv_dw.stride = (1, 1)
    aspp = nn.Module()
    for d in (1, 2, 3, 4):
        branch = nn.Sequential(nn.Conv2d(320, 80, 3, padding=d, dilation=d), nn.BatchNorm2d(80), nn.ReLU())
        setattr(aspp, f"aspp_d{d}", branch)
    official.aspp = nn.Sequential(aspp)
    official.heatmap_outputs_res1 = nn.Sequential(nn.Conv2d(320, num_landmarks, 1))

    def forward(images):
        x = images
        for layer in (official.pretrained.layer1, official.pretrained.layer2, official.pretrained.layer3,
                      official.pretrained.layer4):  # fmt: skip
            x = layer(x)
        x = torch.cat([getattr(aspp, f"aspp_d{d}")(x) for d in (1, 2, 3, 4)], dim=1)
        return official.heatmap_outputs_res1(x)

    official.forward = forward
    with torch.no_grad():
        for module in official.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 1.5)
    return official.eval()


def train_tiny_ensemble(tiny_overrides: list[str], models_dir: Path, run_dir: Path, *extra: str):
    """Train a tiny ensemble on the tiny scene (trainer=debug: one step per member) into a models folder of its own;
    returns (config, the run's return value, the ensemble folder). ``run_dir`` is the run's working directory."""
    from sldstar.pipelines.train import run

    old = os.getcwd()
    os.chdir(run_dir)  # without Hydra the run directory is the working directory
    try:
        cfg = compose_config("train", [*tiny_overrides, f"paths.models_dir={models_dir}", "trainer=debug",
                                       "data.patch_size=32", "data.batch_size=2", "data.num_workers=0",
                                       "data.val_max_images=1", "scene.image_downsample=1", *extra])
        result = run(cfg)
    finally:
        os.chdir(old)
    return cfg, result, Path((run_dir / "ensemble_dir.txt").read_text().strip())
