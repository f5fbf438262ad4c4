"""Heatmap -> detection extraction: sub-pixel accuracy, the official global-centroid quirk, thresholds."""

import math

import numpy as np
import pytest
import torch

from sldstar.localization.detections import (
    DetectionConfig,
    DetectionInputError,
    Detections,
    candidates_apart,
    detection_weights,
    extract_detections,
    match_weights,
    refine_across_scales,
    scaled_input_size,
)

H, W = 44, 80  # 640x352 input at stride 8
SIGMA = 2.5  # the SLD* target sigma in heatmap cells (official ``utils/heatmap.py``)


def gaussian(x0: float, y0: float, peak: float = 1.0, h: int = H, w: int = W, sigma: float = SIGMA):
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    return peak * torch.exp(-((xs - x0) ** 2 + (ys - y0) ** 2) / (2 * sigma**2))


def window_reference(heat: np.ndarray, window: int):
    """Independent per-map implementation of the documented window rule (explicit loops)."""
    h, w = heat.shape
    i, j = np.unravel_index(np.argmax(heat), heat.shape)
    r = window // 2
    ry, rx = min(r, i, h - 1 - i), min(r, j, w - 1 - j)
    sx = sy = total = 0.0
    for y in range(i - ry, i + ry + 1):
        for x in range(j - rx, j + rx + 1):
            value = max(float(heat[y, x]), 0.0)
            sx, sy, total = sx + value * x, sy + value * y, total + value
    if total == 0:
        return float(heat[i, j]), float(j), float(i)
    return float(heat[i, j]), sx / total, sy / total


def test_window_recovers_subpixel_blob_positions():
    centres = [(23.37, 11.61), (60.92, 30.08), (5.5, 20.25)]
    heat = torch.stack([torch.stack([gaussian(x, y) for x, y in centres])] * 2).float()  # (2, 3, H, W)
    det = extract_detections(heat, output_stride=8)
    assert isinstance(det, Detections)
    assert det.peak.shape == (2, 3) and det.uv.shape == (2, 3, 2) and det.detected.shape == (2, 3)
    cells = det.uv / 8.0
    for l, (x, y) in enumerate(centres):
        assert torch.all((cells[:, l, 0] - x).abs() < 0.1)
        assert torch.all((cells[:, l, 1] - y).abs() < 0.1)
    assert det.detected.all()
    # uv is in input pixels: cell * stride, no half-pixel offset (``generate_heat_maps_gpu``).
    unit = extract_detections(heat, output_stride=1)
    torch.testing.assert_close(det.uv, unit.uv * 8.0)


def test_quadratic_recovers_a_peaked_sigmoid_response_where_the_window_mean_is_pulled_to_the_cell():
    """A focal-trained head answers with a narrow peak over a background that is not zero: sigmoid of a logit
    parabola (a Gaussian in odds) of sigma 0.7 cells above a floor of p = 0.12. The log-odds parabola's vertex is
    the landmark; the window mean is pulled towards the centre of its window, the argmax cell."""
    centres = [(23.37, 11.61), (60.62, 30.35), (5.29, 20.75), (40.5, 43.0)]  # the last one on the bottom border
    logits = torch.stack([(torch.log(gaussian(x, y, sigma=0.7) + 1e-9) + 3.0).clamp(min=-2.0) for x, y in centres])
    heat = torch.sigmoid(logits)[None].float()  # (1, 4, H, W), peaks about 0.95
    quadratic = extract_detections(heat, output_stride=8, method="quadratic").uv[0] / 8.0
    window = extract_detections(heat, output_stride=8, window=5).uv[0] / 8.0
    for l, (x, y) in enumerate(centres[:3]):
        assert abs(quadratic[l, 0] - x) < 0.02 and abs(quadratic[l, 1] - y) < 0.02
        assert max(abs(window[l, 0] - x), abs(window[l, 1] - y)) > 0.05
    # at the border the row is not fitted (no neighbour below): x is still sub-pixel, y stays on the argmax row
    assert abs(quadratic[3, 0] - 40.5) < 0.02 and quadratic[3, 1] == 43.0
    assert extract_detections(heat, output_stride=8, method="quadratic", threshold=0.99).detected.sum() == 0


def test_window_picks_the_higher_blob_while_global_centroid_averages():
    high, low = (20.3, 15.7), (60.6, 28.2)
    heat = (gaussian(*high, peak=1.0) + gaussian(*low, peak=0.8))[None, None].float()
    window = extract_detections(heat, 8, method="window")
    assert abs(window.uv[0, 0, 0].item() / 8 - high[0]) < 0.1
    assert abs(window.uv[0, 0, 1].item() / 8 - high[1]) < 0.1

    official = extract_detections(heat, 8, method="global_centroid")
    # Independent evaluation of the official formula: zero <= 0.3, square, centroid with +1e-4.
    h = heat[0, 0].double().numpy()
    h = np.where(h > 0.3, h, 0.0) ** 2
    ys, xs = np.mgrid[:H, :W]
    expected = np.array([(h * xs).sum(), (h * ys).sum()]) / (h.sum() + 1e-4)
    np.testing.assert_allclose(official.uv[0, 0].numpy() / 8, expected, atol=1e-3)
    # The documented bug: the location lands between the blobs, far from both.
    x = expected[0]
    assert high[0] + 10 < x < low[0] - 10
    assert official.peak[0, 0].item() == pytest.approx(window.peak[0, 0].item())


def test_detection_thresholds_window_vs_official():
    peaks = [0.2, 0.3, 0.31, 0.5, 0.548, 0.6, 1.2]
    heat = torch.stack([gaussian(40.0, 20.0, peak=p) for p in peaks])[None].float()  # (1, 7, H, W)
    window = extract_detections(heat, 8, threshold=0.3, method="window")
    official = extract_detections(heat, 8, threshold=0.3, method="global_centroid")
    np.testing.assert_allclose(window.peak[0].numpy(), peaks, rtol=1e-6)
    # Paper: prune v <= 0.3 (strict). Official: (v * [v > 0.3])^2 > 0.3, i.e. v > sqrt(0.3) = 0.5477.
    assert window.detected[0].tolist() == [False, False, True, True, True, True, True]
    assert official.detected[0].tolist() == [p > math.sqrt(0.3) for p in peaks]
    assert official.detected[0].tolist() == [False, False, False, False, True, True, True]
    higher = extract_detections(heat, 8, threshold=0.55, method="window")
    assert higher.detected[0].tolist() == [p > 0.55 for p in peaks]


def test_vectorised_window_equals_per_landmark_loop():
    gen = torch.Generator().manual_seed(0)
    B, L, h, w = 2, 6, 20, 30
    heat = 0.2 * torch.randn(B, L, h, w, generator=gen, dtype=torch.float64)
    # Peaks in the interior, at corners and on edges (where the window must shrink).
    peaks_at = [(10, 15), (0, 0), (19, 29), (1, 28), (18, 3), (7, 0)]
    for b in range(B):
        for l, (i, j) in enumerate(peaks_at):
            heat[b, l] += gaussian(j + 0.3 * b, i - 0.2 * b, peak=1.5, h=h, w=w)
    for window in (1, 5, 17):
        det = extract_detections(heat, 4, window=window)
        for b in range(B):
            for l in range(L):
                peak, x, y = window_reference(heat[b, l].numpy(), window)
                assert det.peak[b, l].item() == pytest.approx(peak, abs=1e-12)
                np.testing.assert_allclose(det.uv[b, l].numpy(), [4 * x, 4 * y], atol=1e-9)


def test_border_window_stays_centred_on_the_peak():
    # True centre 0.3 cells from the left edge: a one-sided window would be pulled ~2 cells inwards.
    heat = gaussian(0.3, 20.0)[None, None]
    det = extract_detections(heat, 1)
    assert abs(det.uv[0, 0, 0].item() - 0.3) <= 0.3 + 1e-9
    assert abs(det.uv[0, 0, 1].item() - 20.0) < 1e-6
    h = heat[0, 0].numpy()
    one_sided = (h[12:29, 0:9] * np.arange(9)).sum() / h[12:29, 0:9].sum()
    assert one_sided > 1.5  # what the centred window avoids


def test_negative_values_are_clipped_before_weighting():
    heat = gaussian(30.4, 20.6) - 0.5 * gaussian(36.0, 20.0, sigma=1.0)  # a negative dip inside the window
    clipped = heat.clamp(min=0)
    a = extract_detections(heat[None, None], 8)
    b = extract_detections(clipped[None, None], 8)
    torch.testing.assert_close(a.uv, b.uv)


def test_map_without_positive_values_falls_back_to_argmax_and_is_not_detected():
    heat = -torch.ones(1, 1, H, W)
    heat[0, 0, 7, 9] = -0.1
    det = extract_detections(heat, 8)
    assert det.uv[0, 0].tolist() == [72.0, 56.0]
    assert not det.detected[0, 0]


def test_half_precision_input_and_matches_helper():
    heat = torch.stack([gaussian(12.25, 30.5, peak=0.9), gaussian(50.0, 10.0, peak=0.2)])[None].half()
    det = extract_detections(heat, 8)
    assert det.uv.dtype == torch.float32
    channels, uv, peak = det.matches(0)
    assert channels.tolist() == [0]
    np.testing.assert_allclose(uv[0] / 8, [12.25, 30.5], atol=0.1)
    # The grid maximum of an off-grid Gaussian: cell (30, 12) is (0.25, 0.5) cells from the centre.
    assert peak[0] == pytest.approx(0.9 * math.exp(-(0.25**2 + 0.5**2) / (2 * SIGMA**2)), abs=1e-3)
    with pytest.raises(DetectionInputError, match="image_index"):
        det.matches(1)


def test_detection_weights():
    peak = torch.tensor([0.5, 0.9, -0.1])
    torch.testing.assert_close(detection_weights(peak, 2.0), torch.tensor([0.25, 0.81, 0.0]))
    torch.testing.assert_close(detection_weights(peak, 0.0), torch.ones(3))
    np.testing.assert_allclose(detection_weights(np.array([0.5, 0.9]), 1.5), [0.5**1.5, 0.9**1.5])
    np.testing.assert_array_equal(detection_weights(np.array([0.5, 0.0]), 0), [1.0, 1.0])
    with pytest.raises(DetectionInputError, match="exponent"):
        detection_weights(peak, -1.0)


@pytest.mark.parametrize(
    "heat, kwargs, match",
    [
        (torch.zeros(3, H, W), {}, "shape"),
        (torch.zeros(1, 1, H, W, dtype=torch.int64), {}, "floating"),
        (torch.zeros(1, 1, H, W), {"window": 16}, "odd"),
        (torch.zeros(1, 1, H, W), {"method": "nms"}, "method"),
        (torch.zeros(1, 1, H, W), {"output_stride": 0}, "output_stride"),
        ([[1.0]], {}, "torch.Tensor"),
    ],
)
def test_bad_input_raises(heat, kwargs, match):
    kwargs = {"output_stride": 8, **kwargs}
    with pytest.raises(DetectionInputError, match=match):
        extract_detections(heat, **kwargs)


def square_window_reference(heat: np.ndarray, window: int):
    """The public SLD's compute_2d3d (branch main), per map with explicit loops: the patch side is
    P = min(1 + 2 * (distance of the argmax to the nearest border), window), weighted by the clipped values."""
    h, w = heat.shape
    i, j = np.unravel_index(np.argmax(heat), heat.shape)
    P = int(min(1 + 2 * min(i, h - 1 - i, j, w - 1 - j), window))
    patch = np.clip(heat[i - P // 2:i + P // 2 + 1, j - P // 2:j + P // 2 + 1], 0, None)
    xs, ys = np.meshgrid(np.arange(j - P // 2, j + P // 2 + 1), np.arange(i - P // 2, i + P // 2 + 1))
    if patch.sum() == 0:
        return float(heat[i, j]), float(j), float(i)
    return float(heat[i, j]), (patch * xs).sum() / patch.sum(), (patch * ys).sum() / patch.sum()


def test_square_window_is_the_public_sld_rule():
    gen = torch.Generator().manual_seed(1)
    B, L, h, w = 1, 6, 88, 160  # 640 x 352 at ds 4
    heat = 0.1 * torch.randn(B, L, h, w, generator=gen, dtype=torch.float64)
    peaks_at = [(40, 80), (0, 5), (87, 159), (3, 100), (50, 2), (86, 40)]
    for l, (i, j) in enumerate(peaks_at):
        heat[0, l] += gaussian(j + 0.3, i - 0.2, peak=1.5, h=h, w=w, sigma=5.0)
    det = extract_detections(heat, 4, threshold=0.1, window=17, method="square_window")
    per_axis = extract_detections(heat, 4, threshold=0.1, window=17, method="window")
    for l in range(L):
        peak, x, y = square_window_reference(heat[0, l].numpy(), 17)
        assert det.peak[0, l].item() == pytest.approx(peak, abs=1e-12) and det.detected[0, l]
        np.testing.assert_allclose(det.uv[0, l].numpy(), [4 * x, 4 * y], atol=1e-9)
    # in the interior both rules agree; near a border the square one narrows both axes
    torch.testing.assert_close(det.uv[0, 0], per_axis.uv[0, 0])
    assert not torch.allclose(det.uv[0, 3], per_axis.uv[0, 3])


def test_refinement_averages_the_scales_near_the_native_detection_with_their_peaks():
    # landmark 0: native at (10, 10) peak 1, the other scale at (12, 10) peak 0.5: their peak-weighted mean
    # landmark 1: the other scale's detection is 6 px away (another peak): ignored
    # landmark 2: the native input does not detect it: its native position stays, whatever the other scale says
    uv = np.array([[[[10.0, 10.0], [50.0, 20.0], [30.0, 30.0]]],
                   [[[12.0, 10.0], [56.0, 20.0], [31.0, 30.0]]]])
    peak = np.array([[[1.0, 0.8, 0.2]], [[0.5, 0.9, 0.9]]])
    detected = np.array([[[True, True, False]], [[True, True, True]]])
    out = refine_across_scales(uv, peak, detected)
    np.testing.assert_allclose(out[0, 0], [(10 * 1.0 + 12 * 0.5) / 1.5, 10.0])
    np.testing.assert_allclose(out[0, 1], [50.0, 20.0])
    np.testing.assert_allclose(out[0, 2], [30.0, 30.0])
    # a scale that does not detect the landmark does not refine it, however close its peak
    undetected = detected.copy()
    undetected[1, 0, 0] = False
    np.testing.assert_allclose(refine_across_scales(uv, peak, undetected)[0, 0], [10.0, 10.0])
    # one scale alone is the native detection
    np.testing.assert_array_equal(refine_across_scales(uv[:1], peak[:1], detected[:1]), uv[0])
    with pytest.raises(DetectionInputError, match="refine_across_scales"):
        refine_across_scales(uv[..., 0], peak, detected)


def test_scaled_input_sizes_are_multiples_of_the_stride_and_refine_and_candidate_scales_are_checked():
    assert scaled_input_size((640, 352), 1.25, 8) == (800, 440)
    assert scaled_input_size((640, 352), 1.5, 8) == (960, 528)
    assert scaled_input_size((96, 64), 0.01, 8) == (8, 8)
    assert DetectionConfig(refine_scales=[1.25, 1.5]).refine_scales == (1.25, 1.5)
    DetectionConfig(refine_scales=[]).validate()
    for bad in ([0.0], [-1.0], ["1.5"], [float("nan")], 1.5):
        with pytest.raises(DetectionInputError, match="solver.refine_scales"):
            DetectionConfig(refine_scales=bad).validate()
    assert DetectionConfig(candidate_scales=[0.75, 1.5]).candidate_scales == (0.75, 1.5)
    for bad in ([0.0], ["1.5"], 0.75, [1.0]):
        with pytest.raises(DetectionInputError, match="solver.candidate_scales"):
            DetectionConfig(candidate_scales=bad).validate()


def test_candidates_are_the_detections_apart_from_the_native_one_and_from_earlier_candidates():
    # one image, four landmarks; native: 0 and 1 detected, 2 and 3 not
    native_uv = np.array([[[10.0, 10.0], [50.0, 50.0], [0.0, 0.0], [0.0, 0.0]]])
    native_detected = np.array([[True, True, False, False]])
    uv = np.array([
        [[[12.0, 11.0], [60.0, 50.0], [30.0, 30.0], [70.0, 70.0]]],   # scale A
        [[[30.0, 10.0], [61.0, 51.0], [31.0, 31.0], [90.0, 90.0]]],   # scale B
    ])
    detected = np.array([[[True, True, True, False]], [[True, True, True, True]]])
    kept = candidates_apart(uv, detected, native_uv, native_detected)
    # A: landmark 0 within 4 px of its native detection adds nothing; 1 lies 10 px off and 2 is a new landmark;
    # 3 is not detected at A
    np.testing.assert_array_equal(kept[0, 0], [False, True, True, False])
    # B: 0 lies 20 px off its native detection; 1 and 2 repeat A's candidates (within 4 px); 3 is new
    np.testing.assert_array_equal(kept[1, 0], [True, False, False, True])
    # a wider radius merges landmark 1's 10 px candidate into its native detection
    np.testing.assert_array_equal(candidates_apart(uv, detected, native_uv, native_detected, 11.0)[0, 0],
                                  [False, False, True, False])
    with pytest.raises(DetectionInputError, match="candidates_apart"):
        candidates_apart(uv[0], detected, native_uv, native_detected)


def test_matches_are_the_detections_then_the_candidates_weighted_down():
    from sldstar.localization.detections import CANDIDATE_WEIGHT
    from sldstar.localization.ensemble import EnsembleDetections

    peak = np.array([[0.9, 0.2, 0.5]])
    uv = np.array([[[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]])
    det = EnsembleDetections(peak, uv, peak > 0.3, np.array([7, 8, 9]))
    columns, match_uv, match_peak, candidate = det.matches(0)  # no candidate scales: the detections alone
    np.testing.assert_array_equal(columns, [0, 2])
    assert not candidate.any()
    det = EnsembleDetections(peak, uv, peak > 0.3, np.array([7, 8, 9]), candidate_peak=np.array([[[0.6, 0.4, 0.8]]]),
                             candidate_uv=np.array([[[[9.0, 9.0], [8.0, 8.0], [7.0, 7.0]]]]),
                             candidate_detected=np.array([[[False, True, True]]]))
    columns, match_uv, match_peak, candidate = det.matches(0)
    np.testing.assert_array_equal(columns, [0, 2, 1, 2])
    np.testing.assert_array_equal(match_uv, [[1, 1], [3, 3], [8, 8], [7, 7]])
    np.testing.assert_array_equal(candidate, [False, False, True, True])
    np.testing.assert_allclose(match_weights(match_peak, candidate, 2.0),
                               [0.81, 0.25, CANDIDATE_WEIGHT * 0.16, CANDIDATE_WEIGHT * 0.64])
