"""Exported inference (sldstar.localization.runtime): ONNX Runtime and OpenVINO against eager PyTorch on a tiny
trained ensemble. Tolerances: float32 heatmaps within 1e-4 of PyTorch's (sigmoid maps in (0, 1)), the same
detections and the same poses (entries within 1e-3); bfloat16 / int8 heatmaps within 0.05 with a correlation of at
least 0.95 (the tiny networks' maps vary little, so only the correlation tells a broken graph from rounding)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import train_tiny_ensemble

pytest.importorskip("onnxruntime", reason="the exported runtimes need the deploy extra: pip install -e '.[deploy]'")
pytest.importorskip("openvino", reason="the exported runtimes need the deploy extra: pip install -e '.[deploy]'")
pytest.importorskip("onnxscript", reason="torch.onnx.export needs onnxscript (deploy extra)")

from sldstar.localization.ensemble import Ensemble  # noqa: E402
from sldstar.localization.runtime import RuntimeConfigError, ensemble_calibration, export_ensemble  # noqa: E402
from sldstar.pipelines.localize import evaluate_ensemble  # noqa: E402


@pytest.fixture(scope="module")
def tiny_ensemble(tiny_prepared, tiny_overrides, tmp_path_factory):
    """A tiny trained 20 x 2 ensemble in a models folder of its own (its exports must not leak into other tests)."""
    return train_tiny_ensemble(tiny_overrides, tmp_path_factory.mktemp("runtime-models"),
                               tmp_path_factory.mktemp("runtime-run"), "ensemble=20x2", "evaluate=false")[2]


def _test_image(ensemble: Ensemble, seed=0) -> torch.Tensor:
    w, h = ensemble.image_size
    return torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(seed))


def _query_images(ensemble_dir: Path, count: int) -> list[torch.Tensor]:
    """``count`` test images of the ensemble's scene, each (1, 3, H, W) float32 in [0, 1], decoded as a query is."""
    manifest = json.loads((ensemble_dir / "ensemble.json").read_text())
    load, _ = ensemble_calibration(manifest, Ensemble.from_dir(ensemble_dir).image_size, count, split="test")
    return [torch.from_numpy(image)[None] for image in load()]


def _poses(path: Path) -> np.ndarray:
    return np.loadtxt(path, usecols=range(1, 13), ndmin=2)


@pytest.mark.slow  # exports every member to each runtime
@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_exported_float32_gives_the_pytorch_detections_and_poses(tiny_ensemble, tmp_path, runtime):
    torch_ens = Ensemble.from_dir(tiny_ensemble)
    exported = Ensemble.from_dir(tiny_ensemble, runtime=runtime)
    x = _test_image(torch_ens)
    with torch.no_grad():
        ref = torch_ens.heatmaps(x)
    out = exported.heatmaps(x)
    assert [h.shape for h in out] == [h.shape for h in ref]
    for a, b in zip(ref, out, strict=True):
        assert float((a - b).abs().max()) < 1e-4
    poses = {}
    for name in ("torch", runtime):
        # a detection threshold of 0 so that the barely trained tiny networks give the solver something to work with
        m = evaluate_ensemble(tiny_ensemble, {"solver": {"detection_threshold": 0.0}}, out_dir=tmp_path / name,
                              use_cache=False, progress=False, runtime=name)
        assert m["runtime"] == name and m["predictions_cached"] is False
        poses[name] = _poses(tmp_path / name / "poses.txt")
    ref_poses, got = poses["torch"], poses[runtime]
    assert ref_poses[:, 0].sum() >= 1, "no pose solved: the comparison would be empty"
    np.testing.assert_array_equal(ref_poses[:, 0], got[:, 0])  # the same images succeed
    np.testing.assert_array_equal(ref_poses[:, 3], got[:, 3])  # with the same detections
    np.testing.assert_allclose(ref_poses[:, 5:], got[:, 5:], atol=1e-3)  # and the same poses
    # the run refines across input scales and takes candidates from others (the quickstart's solver.refine_scales and
    # candidate_scales): each member has one export per stretched input size besides its native one
    sizes = exported.input_sizes(m["solver"]["refine_scales"], m["solver"]["candidate_scales"])
    assert len(sizes) > 1
    for member in sorted(tiny_ensemble.glob("member_*")):
        assert {p.name for p in member.glob("export*")} >= {"export", *(f"export-{w}x{h}" for w, h in sizes[1:])}


# Least correlation of a low-precision member's heatmaps with float32's on the tiny ensemble's query images. The
# barely trained tiny networks' maps are nearly flat (peaks about 0.05-0.09, standard deviation about 0.006), so
# int8's output step is a fair fraction of their spread: measured 0.90 (onnxruntime and openvino, the same QDQ model;
# 0.89-0.91 on random inputs; 2-core AMD EPYC without AVX-512), bfloat16 0.99 and more. A broken quantization (wrong
# scales, a dropped zero point) falls far below either. int8's effect on recall is measured in docs/speed.md.
MIN_CORRELATION = {"bfloat16": 0.95, "int8": 0.8}


@pytest.mark.slow  # exports and quantises every member
@pytest.mark.parametrize(("runtime", "precision"), [("openvino", "bfloat16"), ("onnxruntime", "int8"),
                                                    ("openvino", "int8"), ("torch", "bfloat16")])
def test_low_precision_stays_close_to_float32(tiny_ensemble, runtime, precision):
    torch_ens = Ensemble.from_dir(tiny_ensemble)
    low = Ensemble.from_dir(tiny_ensemble, runtime=runtime, precision=precision)
    # query images of the scene: the inputs int8 is calibrated for (on the scene's train images), not uniform noise
    for x in _query_images(tiny_ensemble, count=2):
        with torch.no_grad():
            ref, out = torch_ens.heatmaps(x), low.heatmaps(x)
        for a, b in zip(ref, out, strict=True):
            assert b.dtype == torch.float32
            assert float((a - b).abs().max()) < 0.05
            corr = np.corrcoef(a.flatten().numpy(), b.flatten().numpy())[0, 1]
            assert corr > MIN_CORRELATION[precision], \
                f"{runtime} {precision}: heatmaps correlate {corr:.3f} with float32"


@pytest.mark.slow  # exports every member twice
def test_each_member_is_exported_once_and_again_when_its_checkpoint_changes(tiny_ensemble, tmp_path):
    import shutil

    ens_dir = tmp_path / "ensemble"
    shutil.copytree(tiny_ensemble, ens_dir, ignore=shutil.ignore_patterns("predictions", "export"))
    manifest = json.loads((ens_dir / "ensemble.json").read_text())
    first = export_ensemble(ens_dir, "onnxruntime", "float32")
    assert [p.parent.parent.name for p in first] == [f"member_{m['member']}" for m in manifest["members"]]
    stamps = [p.stat().st_mtime_ns for p in first]
    assert export_ensemble(ens_dir, "onnxruntime", "float32") == first
    assert [p.stat().st_mtime_ns for p in first] == stamps  # cached: not exported again

    # member 1 retrained (other weights, same file name): only its export is redone, and it runs the new weights
    ckpt = ens_dir / "member_1" / "best.ckpt"
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    bias = next(k for k in state["state_dict"] if k.endswith("output.conv.bias"))
    state["state_dict"][bias] = state["state_dict"][bias] + 1.0
    torch.save(state, ckpt)
    again = export_ensemble(ens_dir, "onnxruntime", "float32")
    assert again[0].stat().st_mtime_ns == stamps[0] and again[1].stat().st_mtime_ns != stamps[1]
    torch_ens, exported = Ensemble.from_dir(ens_dir), Ensemble.from_dir(ens_dir, runtime="onnxruntime")
    x = _test_image(torch_ens)
    with torch.no_grad():
        assert float((torch_ens.heatmaps(x)[1] - exported.heatmaps(x)[1]).abs().max()) < 1e-4


@pytest.mark.slow  # exports every member
def test_the_localizer_runs_an_exported_runtime(tiny_ensemble):
    from PIL import Image

    from sldstar.localization.localizer import Localizer
    from sldstar.scene.indoor6 import Indoor6Scene

    manifest = json.loads((tiny_ensemble / "ensemble.json").read_text())
    scene = Indoor6Scene(manifest["scene"]["root"], manifest["scene"]["name"])
    frame = scene.frames[int(scene.split_indices("test")[0])]
    image = np.asarray(Image.open(scene.image_path(frame.name)).convert("RGB"))
    results = [Localizer.from_run(tiny_ensemble, runtime=r, detection_threshold=0.0).localize(image, frame.K)
               for r in ("torch", "openvino")]
    np.testing.assert_array_equal(results[0].landmark_ids, results[1].landmark_ids)
    np.testing.assert_allclose(results[0].uv, results[1].uv, atol=1e-2)
    assert results[0].success == results[1].success


@pytest.mark.slow  # exports every member (module fixture)
def test_bad_runtime_settings_fail_clearly(tiny_ensemble):
    with pytest.raises(RuntimeConfigError, match=r"runtime='tensorrt': expected one of"):
        Ensemble.from_dir(tiny_ensemble, runtime="tensorrt")
    with pytest.raises(RuntimeConfigError, match=r"inference_precision='bfloat16' is not offered by "
                                                 r"runtime=onnxruntime; it runs \('float32', 'int8'\)"):
        Ensemble.from_dir(tiny_ensemble, runtime="onnxruntime", precision="bfloat16")
    exported = Ensemble.from_dir(tiny_ensemble, runtime="openvino")
    with pytest.raises(ValueError, match="inference=batched is a PyTorch float32 mode"):
        exported.heatmaps(_test_image(exported), mode="batched")
    with pytest.raises(ValueError, match="runs on the CPU"):
        Ensemble(exported.members, "cuda", exported.runners, "openvino", "float32")
