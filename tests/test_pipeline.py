"""End to end on the tiny synthetic scene: prepare -> train (fast_dev_run) -> evaluate -> reload -> re-solve."""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import compose_config, tiny_training


def test_prepare_outputs_and_second_run_does_no_work(tiny_prepared, tiny_overrides, caplog):
    from sldstar.pipelines.prepare import prepare_from_config

    p = tiny_prepared
    assert p.landmarks.shape == (80, 3)
    for source in ("mesh", "sfm", "sfm_depth"):
        vis = p.visibility(source)
        assert vis.shape == (80, p.scene.num_images)
        assert vis[:, p.scene.split_indices("train")].any()
    assert p.mesh_path.exists() and p.mesh_path.stat().st_size > 0
    reports = p.scene.scene_dir / "reports"
    assert list(reports.glob("label_quality-*.md")) and list(reports.glob("top_view-*.png"))
    caplog.set_level("INFO")
    again = prepare_from_config(compose_config("prepare", tiny_overrides[:2]))
    assert again.landmarks_path == p.landmarks_path
    ran = [r.message for r in caplog.records if "running ->" in r.message]
    assert ran == [], f"second prepare redid stages: {ran}"


def test_selection_config_change_gives_new_landmark_file(tiny_prepared, tiny_overrides):
    from omegaconf import OmegaConf

    from sldstar.pipelines.prepare import landmark_stage

    cfg = compose_config("prepare", [*tiny_overrides[:2], "scene.selection.initial_radius=0.4"])
    tag, path, _ = landmark_stage(tiny_prepared.scene, OmegaConf.to_container(cfg.scene, resolve=True))
    assert path != tiny_prepared.landmarks_path and path.exists()


def test_coverage_order_is_a_new_file_of_the_same_landmarks_and_null_keeps_the_old_one(tiny_prepared, tiny_overrides):
    from omegaconf import OmegaConf

    from sldstar.pipelines.prepare import landmark_stage
    from sldstar.scene.indoor6 import read_landmarks

    def stage(*overrides):
        cfg = compose_config("prepare", [*tiny_overrides[:2], *overrides])
        return landmark_stage(tiny_prepared.scene, OmegaConf.to_container(cfg.scene, resolve=True))[1]

    # null is the official order and stays out of the hash: scenes prepared before the key keep their files
    assert stage("++scene.selection.coverage_target=null") == tiny_prepared.landmarks_path
    reordered = stage("++scene.selection.coverage_target=3")
    assert reordered != tiny_prepared.landmarks_path
    official, covered = read_landmarks(tiny_prepared.landmarks_path), read_landmarks(reordered)
    assert sorted(map(tuple, official.tolist())) == sorted(map(tuple, covered.tolist()))
    assert not np.array_equal(official, covered)


def test_train_writes_ensemble_and_metrics(tiny_ensemble):
    from pathlib import Path

    from sldstar.evaluation.metrics import METRIC_KEYS

    cfg, recall, run_dir = tiny_ensemble.cfg, tiny_ensemble.recall, tiny_ensemble.run_dir
    # other test modules train into the same session data folder, so find this run's ensemble by its pointer
    ens = Path((run_dir / "ensemble_dir.txt").read_text().strip())
    assert ens == tiny_ensemble.ensemble_dir
    assert ens.parent == Path(cfg.paths.models_dir) / cfg.scene.name
    assert ens.name.startswith("sldstar-20x2-default-mesh")
    manifest = json.loads((ens / "ensemble.json").read_text())
    ids = np.concatenate([m["landmark_ids"] for m in manifest["members"]])
    np.testing.assert_array_equal(np.sort(ids), np.arange(40))
    assert all(0.0 < m["train_image_coverage"] <= 1.0 for m in manifest["members"])
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(metrics)
    assert metrics["recall_5cm_5deg"] == recall and 0.0 <= recall <= 1.0
    assert metrics["num_members"] == 2 and metrics["num_landmarks"] == 40


def test_checkpoint_loads_alone_and_predicts(tiny_ensemble):
    import torch

    from sldstar.models.lightning_module import LandmarkDetectorModule
    from sldstar.pipelines.localize import find_ensemble_dir

    ckpt = find_ensemble_dir(tiny_ensemble.run_dir) / "member_0" / "best.ckpt"
    module = LandmarkDetectorModule.load_from_checkpoint(ckpt, map_location="cpu").eval()
    w, h = module.hparams.image_size
    assert module.landmarks_xyz.shape == (20, 3) and module.output_stride == 8
    with torch.no_grad():
        heat = module(torch.rand(1, 3, h, w))
    assert heat.shape == (1, 20, h // 8, w // 8)


def test_resolve_with_other_exponent_uses_cached_predictions(tiny_ensemble, tmp_path, monkeypatch):
    from sldstar.pipelines import localize
    from sldstar.pipelines.localize import evaluate_ensemble, find_ensemble_dir

    monkeypatch.setattr(localize, "RETIME_IMAGES", 2)
    cfg, run_dir = tiny_ensemble.cfg, tiny_ensemble.run_dir
    ens = find_ensemble_dir(run_dir)
    # the training run's settings (its detections are cached), only the exponent changes
    assert cfg.solver.weight_exponent != 1.0
    m = evaluate_ensemble(ens, {"solver": {"weight_exponent": 1.0}}, out_dir=tmp_path, progress=False)
    assert m["predictions_cached"] is True and m["solver"] == {**cfg.solver, "weight_exponent": 1.0}
    # the cached detections are re-timed in this job, on RETIME_IMAGES images
    assert m["timed_images"] == 2 < m["num_images"] and m["time_network_s"] > 0
    assert (tmp_path / "metrics.json").exists() and (tmp_path / "poses.txt").exists()
    lines = (tmp_path / "poses.txt").read_text().splitlines()
    assert lines[0].startswith("# image_name") and len(lines) == 1 + m["num_images"]


def test_released_labels_are_read_as_they_are(tiny_prepared, tiny_overrides):
    from sldstar.pipelines.prepare import prepare_from_config
    from sldstar.scene.indoor6 import SceneFormatError, write_landmarks, write_visibility

    scene = tiny_prepared.scene
    write_landmarks(scene.landmarks_dir / "landmarks-30v10.txt", tiny_prepared.landmarks[:30])
    write_visibility(scene.landmarks_dir / "visibility-30v10_depth_normal.txt",
                     tiny_prepared.visibility("mesh")[:30])
    overrides = [*tiny_overrides[:2], "visibility=release", "visibility.landmark_file=landmarks-30v10.txt",
                 "visibility.visibility_file=visibility-30v10_depth_normal.txt"]
    p = prepare_from_config(compose_config("prepare", overrides))
    assert p.num_landmarks == 30 and p.visibility("file").shape == (30, scene.num_images)
    write_visibility(scene.landmarks_dir / "visibility-30v10_depth_normal.txt", np.zeros((30, 3), bool))
    with pytest.raises(SceneFormatError, match="visibility-30v10_depth_normal.txt: expected 30 rows"):
        prepare_from_config(compose_config("prepare", overrides))


def test_mesh_labels_without_depth_files_fail_clearly(tiny_prepared, tmp_path):
    import shutil

    from sldstar.pipelines.prepare import mesh_stage
    from sldstar.scene.indoor6 import Indoor6Scene

    src = tiny_prepared.scene
    shutil.copytree(src.scene_dir, tmp_path / src.name, ignore=shutil.ignore_patterns("depth"))
    shutil.copytree(src.root / "indoor6-colmap", tmp_path / "indoor6-colmap")
    scene = Indoor6Scene(tmp_path, src.name)
    with pytest.raises(FileNotFoundError, match=r"depth: no depth maps found .* \(use visibility=sfm"):
        mesh_stage(scene, {"alignment": {}, "tsdf": {}}, progress=False)


def test_localizer_api_and_figure(tiny_ensemble, tmp_path):
    from pathlib import Path

    from sldstar.localization.localizer import Localizer
    from sldstar.scene.indoor6 import Indoor6Scene, read_image

    cfg, run_dir = tiny_ensemble.cfg, tiny_ensemble.run_dir
    loc = Localizer.from_run(run_dir)
    scene = Indoor6Scene(cfg.paths.data_dir, cfg.scene.name)
    frame = scene.frames[int(scene.split_indices("test")[0])]
    image = read_image(scene.image_path(frame.name))
    result = loc.localize(image, frame.K)
    assert set(result.timings) == {"network", "detection", "solver"}
    assert len(result.uv) == len(result.landmark_ids) == len(result.xyz) == len(result.weights)
    assert result.success or result.reason  # a failure is reported, never raised
    out = loc.draw(image, frame.K, result, tmp_path / "fig6.png", frame.R, frame.t)
    assert Path(out).stat().st_size > 1000


def test_peak_check_reads_a_member_checkpoint_alone(tiny_ensemble):
    from sldstar.evaluation.peak_check import check_checkpoint
    from sldstar.pipelines.localize import find_ensemble_dir

    ckpt = find_ensemble_dir(tiny_ensemble.run_dir) / "member_0" / "best.ckpt"
    offsets, about = check_checkpoint(ckpt, split="train", max_images=3)
    assert about["landmarks"] == 20 and about["split"] == "train"
    assert len(offsets.distance_cells) > 0 and np.all(np.isfinite(offsets.distance_cells))
    assert set(offsets.landmark_id) <= set(range(40)) and len(np.unique(offsets.frame)) <= 3


@pytest.mark.slow  # evaluates the ensemble twice
def test_batched_inference_gives_the_same_poses(tiny_ensemble, tmp_path):
    from sldstar.pipelines.localize import evaluate_ensemble, find_ensemble_dir

    ens = find_ensemble_dir(tiny_ensemble.run_dir)
    # a low detection threshold so the barely trained tiny networks give the solver something to work with
    poses = {}
    for mode in ("sequential", "batched"):
        m = evaluate_ensemble(ens, {"inference": mode, "solver": {"detection_threshold": 0.0}},
                              out_dir=tmp_path / mode, use_cache=False, progress=False)
        assert m["predictions_cached"] is False and m["inference"] == mode
        poses[mode] = np.loadtxt(tmp_path / mode / "poses.txt", usecols=range(1, 13))
    seq, bat = poses["sequential"], poses["batched"]
    assert seq[:, 0].sum() >= 1, "no pose solved: the comparison would be empty"
    np.testing.assert_array_equal(seq[:, 0], bat[:, 0])  # the same images succeed
    np.testing.assert_array_equal(seq[:, 3], bat[:, 3])  # with the same detections
    np.testing.assert_allclose(seq[:, 5:], bat[:, 5:], atol=1e-3)  # and the same poses


@pytest.mark.slow  # trains one member for up to 6 + 6 epochs
def test_time_guard_is_recorded_and_a_larger_guard_resumes(tiny_prepared, tiny_overrides, tmp_path, monkeypatch):
    """trainer.max_time is not in the ensemble key: a member it stopped is marked in done.json, reused while the
    guard stays, and trained to its last epoch once the guard is lifted (same ensemble folder)."""
    from sldstar.pipelines.members import ensemble_dir
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)

    def train(max_time):
        cfg = tiny_training(tiny_overrides, tmp_path / "models", "ensemble=20x1", f"trainer.max_time={max_time}",
                            "trainer.max_epochs=6")
        run(cfg)
        member = ensemble_dir(cfg, tiny_prepared) / "member_0"
        return member, json.loads((member / "done.json").read_text())

    member, stopped = train("00:00:00:01")
    assert stopped["stopped_by_max_time"] is True and 1 <= stopped["epochs"] < 6  # whole epochs only
    assert stopped["max_time"] == "00:00:00:01"
    written = {f: (member / f).stat().st_mtime_ns for f in ("done.json", "best.ckpt")}
    again_dir, again = train("00:00:00:01")  # same guard: reused as it is, nothing trained or rewritten
    assert again_dir == member and again == stopped
    assert {f: (member / f).stat().st_mtime_ns for f in written} == written
    lifted_dir, lifted = train("null")
    assert lifted_dir == member and lifted["stopped_by_max_time"] is False and lifted["epochs"] == 6
    # last.ckpt is the newest epoch (what a resume continues from), whether or not that epoch was the best
    import torch

    last = torch.load(member / "last.ckpt", map_location="cpu", weights_only=False)
    assert (last["epoch"], last["global_step"]) == (5, 12)


def test_validating_every_other_epoch_still_saves_every_epoch_to_resume_from(tiny_prepared, tiny_overrides, tmp_path,
                                                                              monkeypatch):
    """trainer.check_val_every_n_epoch=2: best.ckpt is the best validated epoch, last.ckpt still the newest epoch
    (Lightning would save it only after a validation, so a resume would repeat the epoch after it)."""
    import torch

    from sldstar.pipelines.members import ensemble_dir
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)
    cfg = tiny_training(tiny_overrides, tmp_path / "models", "ensemble=20x1", "trainer.max_epochs=3",
                        "trainer.check_val_every_n_epoch=2")
    run(cfg)
    member = ensemble_dir(cfg, tiny_prepared) / "member_0"
    last = torch.load(member / "last.ckpt", map_location="cpu", weights_only=False)
    best = torch.load(member / "best.ckpt", map_location="cpu", weights_only=False)
    assert last["epoch"] == 2  # the third epoch, not validated
    assert best["epoch"] == 1  # the only validated one (the second)


def test_ema_decay_keeps_the_moving_average_and_null_leaves_the_key_as_before(tiny_prepared, tiny_overrides,
                                                                             tmp_path, monkeypatch):
    """optim.ema_decay: best.ckpt holds the moving average of the weights (the trained ones beside it), which the
    ensemble loads; it is in the ensemble key, while null (the default) leaves the key of the maps trained before."""
    import torch
    from omegaconf import OmegaConf

    from sldstar.localization.ensemble import Ensemble
    from sldstar.pipelines.members import ensemble_key
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)
    plain = tiny_training(tiny_overrides, tmp_path / "models", "ensemble=20x1")
    before = OmegaConf.to_container(plain, resolve=True)
    del before["optim"]["ema_decay"]  # a config written before the key existed
    assert ensemble_key(OmegaConf.create(before), tiny_prepared) == ensemble_key(plain, tiny_prepared)
    averaged = tiny_training(tiny_overrides, tmp_path / "models", "ensemble=20x1", "optim.ema_decay=0.5")
    assert ensemble_key(averaged, tiny_prepared)["optim"]["ema_decay"] == 0.5
    run(averaged)
    member = Path((tmp_path / "ensemble_dir.txt").read_text().strip()) / "member_0"
    ckpt = torch.load(member / "best.ckpt", map_location="cpu", weights_only=False)
    average, trained = ckpt["state_dict"], ckpt["current_model_state"]
    assert average.keys() == trained.keys()
    moved = [k for k, v in average.items() if v.is_floating_point() and not torch.equal(v, trained[k])]
    assert any("backbone" in k for k in moved) and any("head" in k for k in moved), moved[:5]
    loaded = Ensemble.from_dir(member.parent, "cpu").members[0].state_dict()
    for name in moved[:20]:
        torch.testing.assert_close(loaded[name], average[name], msg=name)


def _weights(checkpoint):
    import torch

    return torch.load(checkpoint, map_location="cpu", weights_only=False)["state_dict"]


@pytest.mark.slow  # trains a member alone
def test_a_member_does_not_depend_on_what_was_trained_before_it(tiny_prepared, tiny_ensemble, tiny_overrides,
                                                                 tmp_path, monkeypatch):
    """Member 1 trained after member 0 in one process (the shared ensemble) is the network an ``ensemble.member=1``
    job trains alone: each member is seeded with seed + k before its network is built (what makes equal member keys
    one network)."""
    import torch

    from sldstar.pipelines.members import ensemble_dir
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)
    alone = tiny_training(tiny_overrides, tmp_path / "alone", "ensemble=20x2", "ensemble.member=1")
    run(alone)
    alone_dir = ensemble_dir(alone, tiny_prepared)
    assert alone_dir.name == tiny_ensemble.ensemble_dir.name  # the same ensemble key, in another models folder
    assert "copied_from" not in json.loads((alone_dir / "member_1" / "done.json").read_text())  # trained here
    after_member_0 = _weights(tiny_ensemble.ensemble_dir / "member_1" / "best.ckpt")
    trained_alone = _weights(alone_dir / "member_1" / "best.ckpt")
    assert after_member_0.keys() == trained_alone.keys()
    for name, value in after_member_0.items():
        torch.testing.assert_close(value, trained_alone[name], msg=name)


@pytest.mark.slow  # trains an ensemble
def test_a_finished_member_with_an_equal_key_is_copied_not_trained(tiny_prepared, tiny_ensemble, tiny_overrides,
                                                                   tmp_path, monkeypatch):
    """The default partition's contiguous blocks: 20x3 shares members 0 and 1 with 20x2 (the shared ensemble, copied
    into this test's models folder as a finished job leaves it) and trains only member 2; 20x1 is 20x2's member 0."""
    from sldstar.pipelines.members import ensemble_dir, member_key
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)
    models = tmp_path / "models"
    two = tiny_training(tiny_overrides, models, "ensemble=20x2")
    source = tiny_ensemble.copy_to(models)
    assert source == ensemble_dir(two, tiny_prepared)
    three = tiny_training(tiny_overrides, models, "ensemble=20x3")
    run(three)
    target = ensemble_dir(three, tiny_prepared)
    for k in (0, 1):
        copy, original = target / f"member_{k}", source / f"member_{k}"
        record = json.loads((copy / "done.json").read_text())
        assert record["copied_from"] == str(original) and record["best"] == str(copy / "best.ckpt")
        assert (copy / "best.ckpt").read_bytes() == (original / "best.ckpt").read_bytes()
        assert not (copy / "last.ckpt").exists()  # nothing was trained there
    trained = json.loads((target / "member_2" / "done.json").read_text())
    assert "copied_from" not in trained and (target / "member_2" / "last.ckpt").exists()
    one = tiny_training(tiny_overrides, models, "ensemble=20x1")
    run(one)
    assert json.loads((ensemble_dir(one, tiny_prepared) / "member_0" / "done.json").read_text())["copied_from"] in (
        str(source / "member_0"), str(target / "member_0"))
    # the key is what decides: same landmarks and seed, other ensemble size and partition -> equal keys
    ids = np.arange(20)
    assert member_key(two, tiny_prepared, ids, 0) == member_key(three, tiny_prepared, ids, 0)
    assert member_key(two, tiny_prepared, ids, 0) != member_key(two, tiny_prepared, ids, 1)
    assert member_key(two, tiny_prepared, ids, 0) != member_key(two, tiny_prepared, ids[::-1], 0)


def test_trainer_settings_that_change_the_network_are_in_the_key_and_their_defaults_are_not(
        tiny_prepared, tiny_overrides, tmp_path):
    from sldstar.pipelines.members import ensemble_dir

    def key_dir(*overrides):
        return ensemble_dir(tiny_training(tiny_overrides, tmp_path, "ensemble=20x2", *overrides), tiny_prepared)

    plain = key_dir()
    # Lightning's defaults leave the key (and so the folders trained before these keys entered it) unchanged
    assert key_dir("++trainer.fast_dev_run=false", "++trainer.accumulate_grad_batches=1",
                   "++trainer.check_val_every_n_epoch=1", "++trainer.gradient_clip_val=null") == plain
    # a one-batch debug run is not the full run of the same config; nor are other updates or validation epochs
    for other in ("trainer=debug", "++trainer.accumulate_grad_batches=2", "++trainer.check_val_every_n_epoch=2",
                  "++trainer.gradient_clip_val=1.0", "trainer.max_epochs=3"):
        assert key_dir(other) != plain, other
    assert key_dir("trainer.max_time=00:00:10:00") == plain  # a guard, recorded in done.json instead


@pytest.mark.slow  # trains two members
def test_a_random_partition_copies_nothing(tiny_prepared, tiny_ensemble, tiny_overrides, tmp_path, monkeypatch):
    """A random partition's parts are other landmarks than the default blocks of the finished 20x2 beside it: both
    members are trained, none is copied."""
    from sldstar.pipelines.members import ensemble_dir
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)
    models = tmp_path / "models"
    tiny_ensemble.copy_to(models)
    shuffled = tiny_training(tiny_overrides, models, "ensemble=20x2", "partition=random")
    run(shuffled)
    for k in (0, 1):
        done = json.loads((ensemble_dir(shuffled, tiny_prepared) / f"member_{k}" / "done.json").read_text())
        assert "copied_from" not in done


class _LockHolder:
    """Another process holding a member's lock (as a job training that network would) until ``release()``."""

    def __init__(self, lock):
        import subprocess
        import sys

        code = ("import sys; from filelock import FileLock; lock = FileLock(sys.argv[1]); lock.acquire(); "
                "print('held', flush=True); sys.stdin.read()")
        self.proc = subprocess.Popen([sys.executable, "-c", code, str(lock.lock_file)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "held"

    def release(self):
        if self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait(timeout=30)


def _member_0_lock(cfg, prepared, models):
    from sldstar.io_utils import config_hash
    from sldstar.landmarks.partition import partition_landmarks
    from sldstar.pipelines.members import member_key, member_lock

    first = partition_landmarks(prepared.landmarks[:40], 2, "default")[0]
    return member_lock(models / cfg.scene.name, config_hash(member_key(cfg, prepared, first, 0)))


@pytest.mark.slow  # trains two members while other processes hold and release locks
def test_a_member_another_job_is_training_is_waited_for_then_copied(tiny_prepared, tiny_overrides, tmp_path,
                                                                    monkeypatch, caplog):
    """Jobs running at once that need one network train it once. While another process holds member 0's lock,
    a 20x2 job trains member 1 first, then waits; a 20x1 job waits, and copies the twin the holder finished."""
    import logging
    import shutil
    import threading
    import time

    from sldstar.pipelines.members import ensemble_dir
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)
    two = tiny_training(tiny_overrides, tmp_path / "first", "ensemble=20x2")
    target = ensemble_dir(two, tiny_prepared)
    holder = _LockHolder(_member_0_lock(two, tiny_prepared, tmp_path / "first"))

    def release_when(condition, timeout=120):  # released anyway after the timeout: a failing test must not hang
        deadline = time.monotonic() + timeout
        while not condition() and time.monotonic() < deadline:
            time.sleep(0.2)
        holder.release()

    watcher = threading.Thread(target=release_when, args=(lambda: (target / "member_1" / "done.json").exists(),))
    watcher.start()
    run(two)
    watcher.join()
    done = {k: target / f"member_{k}" / "done.json" for k in (0, 1)}
    assert done[1].stat().st_mtime_ns < done[0].stat().st_mtime_ns  # member 1 did not wait behind member 0
    assert not any("copied_from" in json.loads(d.read_text()) for d in done.values())  # no twin existed: trained

    # a 20x1 job in another models folder waits on member 0; meanwhile "the other job" finishes that network
    one = tiny_training(tiny_overrides, tmp_path / "second", "ensemble=20x1")
    holder = _LockHolder(_member_0_lock(one, tiny_prepared, tmp_path / "second"))
    waiting = threading.Event()

    class _OnWait(logging.Handler):
        def emit(self, record):
            if "waiting for it" in record.getMessage():
                waiting.set()

    handler = _OnWait()
    caplog.set_level("INFO", logger="sldstar.pipelines.members")
    logging.getLogger("sldstar.pipelines.members").addHandler(handler)
    twin = tmp_path / "second" / target.relative_to(tmp_path / "first")

    def finish_twin():
        if waiting.wait(timeout=120):
            shutil.copytree(target, twin)
        holder.release()

    watcher = threading.Thread(target=finish_twin)
    watcher.start()
    try:
        run(one)
    finally:
        watcher.join()
        logging.getLogger("sldstar.pipelines.members").removeHandler(handler)
    copied = json.loads((ensemble_dir(one, tiny_prepared) / "member_0" / "done.json").read_text())
    assert waiting.is_set() and copied["copied_from"] == str(twin / "member_0")


def test_guard_comparison():
    from sldstar.pipelines.members import guard_raised

    assert guard_raised("00:00:32:00", "00:01:30:00") and not guard_raised("00:01:30:00", "00:00:32:00")
    assert guard_raised("00:00:32:00", None) and not guard_raised(None, "00:00:32:00")
    assert guard_raised({"minutes": 32}, {"hours": 1})
    with pytest.raises(ValueError, match="DD:HH:MM:SS"):
        guard_raised("32:00", "00:01:00:00")


@pytest.mark.slow  # trains and evaluates an SLD (ResNet-18 at 1/4, upsampling) end to end
def test_sld_baseline_trains_and_localizes(tiny_overrides, tiny_prepared, tmp_path, monkeypatch):
    """The SLD baseline returns heatmaps at 1/2 (its 1/4 maps upsampled): the training targets must match."""
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)
    cfg = compose_config("train", [*tiny_overrides, f"paths.models_dir={tmp_path / 'models'}", "architecture=sld",
                                   "experiment=cpu_ensemble", "ensemble=20x1", "trainer=debug", "data.patch_size=32",
                                   "data.batch_size=2", "data.num_workers=0", "data.val_max_images=1",
                                   "scene.image_downsample=1"])
    recall = run(cfg)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["recall_5cm_5deg"] == recall and metrics["num_landmarks"] == 20


@pytest.mark.slow  # trains and evaluates a 1/4 network
def test_public_sld_trains_and_localizes_with_its_recipe(tiny_overrides, tiny_prepared, tmp_path, monkeypatch):
    """architecture=sld_public: 1/4 heatmaps and targets, 8 + 8 patches, and main's inference (square window,
    peak > 0.1, weights v, 10 official RANSAC iterations) recorded with the run."""
    from sldstar.models.lightning_module import LandmarkDetectorModule
    from sldstar.pipelines.localize import find_ensemble_dir
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)
    cfg = compose_config("train", [*tiny_overrides, f"paths.models_dir={tmp_path / 'models'}",
                                   "experiment=cpu_ensemble", "architecture=sld_public", "ensemble=20x1",
                                   "trainer=debug", "data.patch_size=32", "data.batch_size=2", "data.num_workers=0",
                                   "data.val_max_images=1", "scene.image_downsample=1"])
    recall = run(cfg)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["recall_5cm_5deg"] == recall and metrics["num_landmarks"] == 20
    assert metrics["solver"]["detection_method"] == "square_window" and metrics["solver"]["method"] == "official"
    ens = find_ensemble_dir(tmp_path)
    assert ens.name.startswith("sld_public-20x1-")
    member = LandmarkDetectorModule.load_from_checkpoint(ens / "member_0" / "best.ckpt", map_location="cpu")
    assert member.output_stride == 4 and member.hparams.detection["method"] == "square_window"


def test_a_source_has_the_same_labels_whichever_job_computes_it(tiny_prepared, tiny_overrides):
    """A visibility=sfm job also computes the mesh and sfm_depth labels (for the label-quality report): with their
    own groups' thresholds, so the report shows the very labels the visibility=mesh job trains on."""
    from sldstar.pipelines.prepare import prepare_from_config

    for source in ("sfm", "sfm_depth"):
        other = prepare_from_config(compose_config("train", [*tiny_overrides, f"visibility={source}"]))
        assert other.visibility_paths["mesh"] == tiny_prepared.visibility_paths["mesh"]
    mesh_job = prepare_from_config(compose_config("train", tiny_overrides))
    sfm_depth_job = prepare_from_config(compose_config("train", [*tiny_overrides, "visibility=sfm_depth"]))
    assert mesh_job.visibility_paths["sfm_depth"] == sfm_depth_job.visibility_paths["sfm_depth"]


@pytest.mark.slow  # trains a member
def test_validation_detection_settings_are_in_the_key_so_another_window_trains_anew(tiny_prepared, tiny_ensemble,
                                                                                     tiny_overrides, tmp_path,
                                                                                     monkeypatch):
    """best.ckpt is the epoch validation liked with solver.window / detection_threshold / detection_method: a run
    with another window must not reuse (nor copy) members chosen with the old one (the shared ensemble's members,
    chosen with the solver group's window, are finished twins in this models folder)."""
    from sldstar.pipelines.members import ensemble_dir, member_key
    from sldstar.pipelines.train import run

    monkeypatch.chdir(tmp_path)
    models = tmp_path / "models"
    tiny_ensemble.copy_to(models)
    window = int(tiny_ensemble.cfg.solver.window)
    assert window != 7
    shared_window = tiny_training(tiny_overrides, models, "ensemble=20x1")
    seven = tiny_training(tiny_overrides, models, "ensemble=20x1", "solver.window=7")
    run(seven)
    assert ensemble_dir(shared_window, tiny_prepared) != ensemble_dir(seven, tiny_prepared)
    ids = np.arange(20)
    assert member_key(shared_window, tiny_prepared, ids, 0) == member_key(tiny_ensemble.cfg, tiny_prepared, ids, 0)
    assert member_key(shared_window, tiny_prepared, ids, 0) != member_key(seven, tiny_prepared, ids, 0)
    done = json.loads((ensemble_dir(seven, tiny_prepared) / "member_0" / "done.json").read_text())
    assert "copied_from" not in done  # trained, not copied from the shared ensemble's member 0
    import torch

    hparams = torch.load(done["best"], map_location="cpu", weights_only=False)["hyper_parameters"]
    assert hparams["detection"]["window"] == 7
    # a solver-only setting (RANSAC threshold) is not in the key: the same network serves every solver sweep
    other_solver = tiny_training(tiny_overrides, models, "ensemble=20x1", "solver.ransac_threshold_px=12")
    assert ensemble_dir(other_solver, tiny_prepared) == ensemble_dir(shared_window, tiny_prepared)
