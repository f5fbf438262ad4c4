"""Shared fixtures, built once per test session and reused by every module that asks for them.

- ``data_dir``: the session's data folder (a fresh temporary folder).
- ``tiny_overrides``: the Hydra overrides of the tiny synthetic scene in ``data_dir`` (oracle SfM, for tests only).
- ``tiny_prepared``: that scene generated and prepared (landmarks, mesh, all three label sources).
- ``tiny_ensemble``: a TRAINED and evaluated 20x2 SLD* ensemble on that scene (``TrainedEnsemble``), in the
  session's default models folder ``data_dir/models``. Tests that need a trained ensemble use this one instead of
  training their own (training is most of the suite's time). It is shared, so never retrain, delete or edit its
  members: to train more members beside it, or to change its files, ``tiny_ensemble.copy_to(models_dir)`` and work
  on the copy. ``TINY_TRAINING`` are its training overrides; a job composed with them (and ``tiny_overrides``, or
  ``tiny_training(...)``) has the same ensemble key, so it reuses these members instead of training them again, as
  a rerun would (it rewrites ``ensemble.json`` with the same content and adds to ``predictions/``; test_report.py).
- ``trained``: the same ensemble as the tuple (config, recall, run folder).
- ``official_efficientnet_sld(L)``: the official network rebuilt from its module layout (random weights).

Compose any entry point's config with ``compose_config("train" | "prepare" | "localize", overrides)``.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from sldstar.pipelines.job_dirs import register_resolvers

CONF = Path(__file__).resolve().parents[1] / "conf"
register_resolvers()  # as the entry scripts do: conf/hydra/default.yaml names sweep folders with it
os.environ.setdefault("WANDB_MODE", "offline")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # one pytest-xdist worker per core (pyproject's addopts): one thread each, or the workers fight over the cores
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)

#: Training overrides of the shared tiny ensemble: one epoch of two steps of 2 patches of 32 px per member (seconds
#: on a CPU), one validation image, the scene at full size (160 x 120), and detection threshold 0, so that the barely
#: trained networks detect every landmark and an evaluation exercises the solver; the official jitter, whatever the
#: quickstart trains with, so that the barely trained networks' heatmaps (which the detection checks read: a stretched
#: query refines a position only where it detects the landmark within a few pixels of the native input) do not change
#: with the quickstart's augmentation. The CPU settings of ``experiment=cpu_ensemble``, independent networks (the
#: quickstart trains one shared network; the tests that need one say ``model=sldstar_shared``), validated every epoch.
#: Not an ensemble size: add ``ensemble=...``.
TINY_TRAINING = ["experiment=cpu_ensemble", "trainer=cpu", "trainer.max_epochs=1", "trainer.limit_train_batches=2",
                 "trainer.enable_progress_bar=false", "data.patch_size=32", "data.batch_size=2", "data.num_workers=0",
                 "data.val_max_images=1", "scene.image_downsample=1", "solver.detection_threshold=0.0",
                 "augmentation=official"]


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


@dataclass(frozen=True)
class TrainedEnsemble:
    """The session's trained tiny ensemble (read-only; see the module docstring).

    ``cfg`` the composed training config, ``run_dir`` the training run's folder (``metrics.json``, ``poses.txt``,
    ``ensemble_dir.txt``), ``ensemble_dir`` the ensemble folder (``ensemble.json``, ``member_<k>/best.ckpt`` and
    ``last.ckpt``, ``done.json``), ``recall`` what ``sldstar.pipelines.train.run`` returned.
    """

    cfg: DictConfig
    run_dir: Path
    ensemble_dir: Path
    recall: float

    def copy_to(self, models_dir: Path) -> Path:
        """Copy the ensemble folder into ``models_dir`` where a job with ``paths.models_dir=<models_dir>`` finds it
        (``<models_dir>/<scene>/<ensemble folder name>``), as an earlier job would have left it; returns the copy."""
        target = Path(models_dir) / self.ensemble_dir.parent.name / self.ensemble_dir.name
        shutil.copytree(self.ensemble_dir, target, ignore=shutil.ignore_patterns("predictions"))
        return target


def tiny_training(tiny_overrides: list[str], models_dir: Path, *extra: str, evaluate: bool = False) -> DictConfig:
    """A training config on the tiny scene with the shared ensemble's training settings (``TINY_TRAINING``), its
    models in ``models_dir``."""
    return compose_config("train", [*tiny_overrides, f"paths.models_dir={models_dir}", *TINY_TRAINING,
                                    f"evaluate={str(evaluate).lower()}", *extra])


@pytest.fixture(scope="session")
def tiny_ensemble(tiny_prepared, tiny_overrides, data_dir, tmp_path_factory) -> TrainedEnsemble:
    from sldstar.pipelines.train import run

    run_dir = tmp_path_factory.mktemp("tiny_ensemble_run")
    # the session's default models folder: jobs started by the tests with the same settings reuse these members
    cfg = tiny_training(tiny_overrides, data_dir / "models", "ensemble=20x2", evaluate=True)
    old = os.getcwd()
    os.chdir(run_dir)  # without Hydra the run directory is the working directory
    try:
        recall = run(cfg)
    finally:
        os.chdir(old)
    ensemble_dir = Path((run_dir / "ensemble_dir.txt").read_text().strip())
    return TrainedEnsemble(cfg, run_dir, ensemble_dir, recall)

@pytest.fixture(scope="session")
def trained(tiny_ensemble) -> tuple:
    """The shared ensemble as the tuple (config, recall, run folder)."""
    return tiny_ensemble.cfg, tiny_ensemble.recall, tiny_ensemble.run_dir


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
        cfg = compose_config("train", [*tiny_overrides, f"paths.models_dir={models_dir}", "experiment=cpu_ensemble",
                                       "trainer=debug", "data.patch_size=32", "data.batch_size=2", "data.num_workers=0",
                                       "data.val_max_images=1", "scene.image_downsample=1", *extra])
        result = run(cfg)
    finally:
        os.chdir(old)
    return cfg, result, Path((run_dir / "ensemble_dir.txt").read_text().strip())
