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
