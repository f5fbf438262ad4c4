"""Paired comparison of two evaluations (sldstar.evaluation.compare, src/compare.py)."""

import math

import numpy as np
import pytest

from sldstar.evaluation.compare import (
    CompareInputError,
    compare,
    comparison_table,
    main,
    mcnemar_p_value,
    read_pose_errors,
    wilson_interval,
)
from sldstar.pipelines.localize import write_evaluation


def write_poses(out_dir, names, rot_deg, trans_m):
    """An evaluation folder as localize.py writes it (failures: rot 180 deg, trans inf, no pose)."""
    n = len(names)
    rot, trans = np.asarray(rot_deg, float), np.asarray(trans_m, float)
    success = np.isfinite(trans)
    R = np.where(success[:, None, None], np.eye(3)[None], np.nan)
    t = np.where(success[:, None], 0.0, np.nan)
    write_evaluation(out_dir, {"recall_5cm_5deg": float("nan")}, list(names), success, rot, trans,
                     np.full(n, 10), np.full(n, 8), R, t)
    return out_dir


def wilson(k, n, z=1.959963984540054):
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def test_wilson_interval_matches_the_formula():
    for k, n in [(0, 40), (20, 40), (36, 40), (40, 40), (3, 7)]:
        assert wilson_interval(k, n) == pytest.approx(wilson(k, n), abs=1e-9)


def test_mcnemar_exact_p_values():
    assert mcnemar_p_value(0, 0) == 1.0
    assert mcnemar_p_value(10, 0) == pytest.approx(2 * 0.5 ** 10)
    assert mcnemar_p_value(0, 10) == pytest.approx(2 * 0.5 ** 10)
    # 9 against 5: two-sided sum of the binomial(14, 1/2) tails at <= 5 and >= 9
    tail = sum(math.comb(14, i) for i in range(6)) / 2 ** 14
    assert mcnemar_p_value(9, 5) == pytest.approx(2 * tail)


def test_paired_counts_from_evaluation_folders(tmp_path):
    names = [f"image-{i:06d}.color.jpg" for i in range(40)]
    rot_a, trans_a = np.full(40, 0.5), np.full(40, 0.015)  # all within 2 cm / 2 deg
    rot_b, trans_b = rot_a.copy(), trans_a.copy()
    trans_b[:6] = 0.03  # six images only A localizes within 2 cm (still within 5 cm)
    rot_b[6:8] = 3.0    # two more lose 2 deg in B
    trans_a[38] = np.inf
    rot_a[38] = 180.0   # A fails one image that B localizes
    a = read_pose_errors(write_poses(tmp_path / "a", names, rot_a, trans_a))
    # B's file lists the images in another order: matched by name
    perm = np.random.default_rng(0).permutation(40)
    b = read_pose_errors(write_poses(tmp_path / "b", [names[i] for i in perm], rot_b[perm], trans_b[perm]))
    rows = {r.name: r for r in compare(a, b)}
    two = rows["recall_2cm_2deg"]
    assert (two.num_images, two.only_a, two.only_b) == (40, 8, 1)
    assert two.recall_a == pytest.approx(39 / 40) and two.recall_b == pytest.approx(32 / 40)
    assert two.interval_a == pytest.approx(wilson(39, 40))
    assert two.p_value == pytest.approx(mcnemar_p_value(8, 1))
    five = rows["recall_5cm_5deg"]
    assert (five.only_a, five.only_b) == (0, 1) and five.p_value == 1.0
    assert rows["recall_1cm_1deg"].recall_a == 0.0
    table = comparison_table(list(rows.values()), "new", "old")
    assert "| 2 cm / 2 deg | 97.5 (" in table and "| only new | only old |" in table


def test_errors_read_back_give_the_evaluations_own_recalls(tmp_path):
    """Errors a hair inside a threshold (0.019996 m, 1.99996 deg) stay inside it through poses.txt, as
    metrics.json counted them; the file's numbers are the evaluation's, not rounded copies."""
    from sldstar.evaluation.metrics import localization_metrics

    rot = np.array([0.5, 1.99996, 0.5, 180.0])
    trans = np.array([0.019996, 0.01, 0.049999, np.inf])
    names = [f"image-{i:06d}.color.jpg" for i in range(4)]
    errors = read_pose_errors(write_poses(tmp_path / "a", names, rot, trans))
    assert np.array_equal(errors.rot_err_deg, rot) and np.array_equal(errors.trans_err_m, trans)
    rows = {r.name: r for r in compare(errors, errors)}
    expected = localization_metrics(rot, trans)
    for name in ("recall_2cm_2deg", "recall_5cm_5deg"):
        assert rows[name].recall_a == pytest.approx(expected[name])
    assert rows["recall_2cm_2deg"].recall_a == pytest.approx(2 / 4)


def test_other_images_are_refused(tmp_path):
    a = read_pose_errors(write_poses(tmp_path / "a", ["x.jpg", "y.jpg"], [1, 1], [0.01, 0.01]))
    b = read_pose_errors(write_poses(tmp_path / "b", ["x.jpg", "z.jpg"], [1, 1], [0.01, 0.01]))
    with pytest.raises(CompareInputError, match=r"(?s)a/poses.txt and .*b/poses.txt hold other images"):
        compare(a, b)


def test_bad_files_name_the_file_and_line(tmp_path):
    with pytest.raises(CompareInputError, match="no such file"):
        read_pose_errors(tmp_path / "missing")
    bad = tmp_path / "poses.txt"
    bad.write_text("# header\nimage-1.jpg 1 0.5 0.01 3 3\nimage-2.jpg 1 half 0.01 3 3\n")
    with pytest.raises(CompareInputError, match=r"poses.txt, line 3: expected"):
        read_pose_errors(bad)
    bad.write_text("# header only\n")
    with pytest.raises(CompareInputError, match="no image lines"):
        read_pose_errors(tmp_path)


def test_command_prints_the_table(tmp_path, capsys):
    names = ["p.jpg", "q.jpg", "r.jpg"]
    write_poses(tmp_path / "a", names, [0.1, 0.1, 0.1], [0.001, 0.001, 0.001])
    write_poses(tmp_path / "b", names, [0.1, 9.0, 0.1], [0.001, 0.5, np.inf])
    main([str(tmp_path / "a"), str(tmp_path / "b" / "poses.txt"), "--labels", "tta", "plain"])
    out = capsys.readouterr().out
    assert "3 images" in out
    assert "| 5 cm / 5 deg | 100.0 (" in out and "| 33.3 (" in out
    assert "| only tta | only plain |" in out
