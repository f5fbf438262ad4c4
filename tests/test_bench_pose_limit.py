"""benchmarks/bench_pose_limit.py solves on the landmark points the localizer uses (the ``landmarks`` setting)."""

import importlib.util
import re
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_pose_limit.py"


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_pose_limit", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def oracle_inliers(text: str) -> float:
    return float(re.search(r"detections and ([0-9.]+) oracle inliers per image", text).group(1))


def test_the_oracle_rows_use_the_re_triangulated_points_when_the_record_says_so(tiny_ensemble, tmp_path, capsys):
    """With landmarks=retriangulated the bench reads the kept points: moved 1 m, no detection is within the RANSAC
    threshold of their projections, while on the SfM points the same detections have oracle inliers."""
    from sldstar.pipelines.localize import evaluate_ensemble

    bench = load_bench()
    ensemble_dir = tiny_ensemble.copy_to(tmp_path / "models")
    evaluate_ensemble(ensemble_dir, {"landmarks": "retriangulated"}, out_dir=tmp_path / "first", progress=False)
    [kept] = (ensemble_dir / "landmarks").glob("retriangulated-*.npz")
    with np.load(kept) as z:
        arrays = dict(z)
    arrays["xyz"] = arrays["sfm_xyz"] + [1.0, 0.0, 0.0]
    np.savez(kept, **arrays)

    run = ["--ensemble", str(tmp_path / "first"), "--split", "test"]
    bench.main([*run, "--override", "landmarks=sfm"])
    on_sfm = capsys.readouterr().out
    bench.main([*run, "--override", "landmarks=retriangulated"])
    moved = capsys.readouterr().out
    assert "| solver |" in on_sfm and "| exact |" in moved
    assert oracle_inliers(on_sfm) > 0.0  # the tiny ensemble: under one per image, but some
    assert oracle_inliers(moved) == 0.0
