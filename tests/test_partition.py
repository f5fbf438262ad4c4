"""Landmark partitions: balanced disjoint covers, the official contiguous blocks, compactness, determinism."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest

from sldstar.landmarks import PARTITION_CRITERIA, PartitionError, part_sizes, partition_landmarks
from sldstar.landmarks.partition import _balanced_assignment


def mean_spread(xyz, parts):
    """Mean over parts of the mean distance of a part's points to its centroid (metres)."""
    return float(np.mean([np.linalg.norm(xyz[p] - xyz[p].mean(0), axis=1).mean() for p in parts]))


@pytest.fixture(scope="module")
def room_points():
    return np.random.default_rng(5).random((203, 3)) * np.array([20.0, 12.0, 3.0])


@pytest.mark.parametrize("criterion", PARTITION_CRITERIA)
@pytest.mark.parametrize("num_landmarks,num_parts", [(203, 8), (200, 8), (203, 1), (12, 12)])
def test_every_criterion_gives_a_disjoint_balanced_cover(room_points, criterion, num_landmarks, num_parts):
    xyz = room_points[:num_landmarks]
    with warnings.catch_warnings():  # one part under another criterion warns (test below); the cover holds anyway
        warnings.simplefilter("ignore", UserWarning)
        parts = partition_landmarks(xyz, num_parts, criterion, seed=1)
    assert len(parts) == num_parts
    allids = np.concatenate(parts)
    np.testing.assert_array_equal(np.sort(allids), np.arange(num_landmarks))  # disjoint and covering
    sizes = np.array([len(p) for p in parts])
    assert sizes.max() - sizes.min() <= 1 and sizes.sum() == num_landmarks
    np.testing.assert_array_equal(np.sort(sizes)[::-1], part_sizes(num_landmarks, num_parts))
    for part in parts:
        assert part.dtype == np.int64 and np.all(np.diff(part) > 0)
    assert [p[0] for p in parts] == sorted(p[0] for p in parts) and parts[0][0] == 0


def test_default_is_the_official_contiguous_blocks(room_points):
    parts = partition_landmarks(room_points[:200], 8, "default")
    for k, part in enumerate(parts):
        np.testing.assert_array_equal(part, np.arange(25 * k, 25 * (k + 1)))
    uneven = partition_landmarks(room_points[:10], 3, "default")
    assert [p.tolist() for p in uneven] == [[0, 1, 2, 3], [4, 5, 6], [7, 8, 9]]
    np.testing.assert_array_equal(part_sizes(10, 3), [4, 3, 3])


@pytest.mark.parametrize("criterion", ["random", "kmeans", "fps"])
def test_a_criterion_with_one_part_warns_that_it_splits_nothing(room_points, criterion):
    with pytest.warns(UserWarning, match=f"criterion '{criterion}' has nothing to split.*ensemble=150x2"):
        (part,) = partition_landmarks(room_points, 1, criterion, seed=0)
    np.testing.assert_array_equal(part, np.arange(len(room_points)))
    with warnings.catch_warnings():  # the default with one part, and any criterion with two, are meant
        warnings.simplefilter("error")
        partition_landmarks(room_points, 1, "default")
        partition_landmarks(room_points, 2, criterion, seed=0)


@pytest.mark.parametrize("criterion", ["random", "kmeans", "fps"])
def test_deterministic_per_seed(room_points, criterion):
    a = partition_landmarks(room_points, 8, criterion, seed=3)
    b = partition_landmarks(room_points, 8, criterion, seed=3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_random_depends_on_seed(room_points):
    a = partition_landmarks(room_points, 8, "random", seed=0)
    b = partition_landmarks(room_points, 8, "random", seed=1)
    assert not all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("criterion", ["kmeans", "fps"])
def test_spatial_criteria_are_compact(room_points, criterion):
    spatial = mean_spread(room_points, partition_landmarks(room_points, 8, criterion, seed=0))
    random = mean_spread(room_points, partition_landmarks(room_points, 8, "random", seed=0))
    assert spatial < 0.7 * random


@pytest.mark.parametrize("criterion", ["kmeans", "fps"])
def test_spatial_criteria_recover_separated_equal_blobs(criterion):
    rng = np.random.default_rng(2)
    centres = np.array([[0.0, 0, 0], [30, 0, 0], [0, 30, 0], [30, 30, 10]])
    blob_of = rng.permutation(np.repeat(np.arange(4), 25))  # shuffled so ids carry no spatial order
    xyz = centres[blob_of] + rng.normal(0, 1.0, (100, 3))
    parts = partition_landmarks(xyz, 4, criterion, seed=0)
    for part in parts:
        assert len(np.unique(blob_of[part])) == 1


def test_balanced_assignment_is_optimal_against_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(5):
        cost = rng.random((7, 3))
        labels = _balanced_assignment(cost, 2, 3)
        best = min(
            sum(cost[i, k] for i, k in enumerate(lab))
            for lab in itertools.product(range(3), repeat=7)
            if sorted(np.bincount(lab, minlength=3)) == [2, 2, 3]
        )
        assert sorted(np.bincount(labels, minlength=3)) == [2, 2, 3]
        np.testing.assert_allclose(cost[np.arange(7), labels].sum(), best, rtol=1e-12)


def test_coincident_positions_still_partition():
    xyz = np.zeros((9, 3))
    for criterion in PARTITION_CRITERIA:
        parts = partition_landmarks(xyz, 3, criterion)
        assert sorted(len(p) for p in parts) == [3, 3, 3]


def test_bad_input_raises():
    xyz = np.random.default_rng(0).random((10, 3))
    with pytest.raises(PartitionError, match="valid: default, random, kmeans, fps"):
        partition_landmarks(xyz, 2, "spectral")
    with pytest.raises(PartitionError, match=r"num_parts must be an integer in \[1, 10\]"):
        partition_landmarks(xyz, 11, "default")
    with pytest.raises(PartitionError, match="num_parts"):
        partition_landmarks(xyz, 0, "default")
    with pytest.raises(PartitionError, match=r"shape \(N, 3\)"):
        partition_landmarks(xyz[:, :2], 2, "default")
    bad = xyz.copy()
    bad[4, 2] = np.nan
    with pytest.raises(PartitionError, match="NaN or inf"):
        partition_landmarks(bad, 2, "kmeans")
    assert issubclass(PartitionError, ValueError)


def test_part_coverage_counts_images_that_see_any_landmark_of_a_part():
    from sldstar.landmarks.partition import part_coverage

    # 4 landmarks x 5 images; images 0-3 are the training split, image 4 is not
    vis = np.array([[1, 1, 0, 0, 1],
                    [0, 1, 0, 0, 1],
                    [0, 0, 0, 1, 1],
                    [0, 0, 0, 0, 1]])
    cov = part_coverage(vis, [np.array([0, 1]), np.array([2, 3])], np.arange(4))
    np.testing.assert_allclose(cov, [0.5, 0.25])
    # a spatial split of a scene seen room by room covers fewer images per part than an interleaved one
    rooms = np.kron(np.eye(2, dtype=int), np.ones((3, 4), dtype=int))  # 6 landmarks, 8 images, 2 rooms
    spatial = part_coverage(rooms, [np.array([0, 1, 2]), np.array([3, 4, 5])], np.arange(8))
    interleaved = part_coverage(rooms, [np.array([0, 3, 4]), np.array([1, 2, 5])], np.arange(8))
    np.testing.assert_allclose(spatial, [0.5, 0.5])
    np.testing.assert_allclose(interleaved, [1.0, 1.0])
