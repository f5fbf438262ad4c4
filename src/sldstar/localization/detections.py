"""Heatmaps -> landmark detections: peak value, sub-pixel 2D position, detected flag, PnP weight.

A detector outputs one heatmap per landmark at output stride ``ds``. Heatmap cell (i, j) (row i, column j)
corresponds to input pixel (x, y) = (ds * j, ds * i): there is no half-pixel offset (``generate_heat_maps_gpu``), so a
sub-pixel cell position (x_cell, y_cell) maps to input pixels by a plain multiplication by ds.

Four sub-pixel methods (docs/official_code.md §8):

- ``"window"`` (the paper's method, default): value-weighted mean of the cell coordinates over a
  ``window x window`` patch centred at the argmax; negative heatmap values are clipped to 0 before
  weighting. At the borders the patch is shrunk symmetrically per axis so it stays centred on the argmax
  (a patch cut off on one side only would pull the estimate towards the interior). A landmark is detected
  iff its raw peak v > threshold (paper: "prune v <= 0.3").
- ``"square_window"`` (the public SLD, branch main ``inference.py``'s ``compute_2d3d``): the same weighted
  mean, but near a border the patch stays square: its side is ``P = min(1 + 2 * d, window)`` with ``d`` the
  distance of the argmax to the nearest of the four borders (17 cells at ds 4 in the official recipe).
- ``"quadratic"``: the vertex of a parabola through the argmax and its two neighbours, per axis, fitted to the
  log-odds of the heatmap (the sigmoid heads' pre-activation; values are clamped into (0, 1) first). A
  Gaussian-like peak is a parabola in log space, so this recovers the sub-cell position where a weighted mean is
  pulled towards the argmax cell by a peaked response (focal-trained heads). Not in the paper; measured on the
  val session (docs/cpu_training.md). Detected iff v > threshold, as ``"window"``.
- ``"global_centroid"`` (the official 3dv24 code, for compatibility): ``h <- h * [h > thr]``, ``h <- h**2``,
  detected iff ``max(h) > thr`` (i.e. v > sqrt(0.3) = 0.548 for thr 0.3), position = weighted centroid over
  the WHOLE map with the official ``+1e-4`` in the denominator. Two blobs above the threshold are averaged
  into a point between them: the official bug this mode reproduces on purpose.

Everything is vectorised over the batch B and the landmarks L and runs on the device of the heatmaps.

Refinement across input scales (``solver.refine_scales``, not in the paper): the networks also run on the image
stretched by each factor given (e.g. 1.25 and 1.5: 800 x 440 and 960 x 528 for a 640 x 352 input), where an 8 px
cell is 6.4 and 5.3 native pixels. The native input alone decides which landmarks are detected and their peaks
(so the detection threshold keeps the meaning it was validated with); each detected landmark's position becomes the
peak-weighted mean of its positions at the scales whose detection lies within REFINE_RADIUS_PX of the native one
(:func:`refine_across_scales`). Measured in docs/cpu_training.md ("Refinement across input scales").

Candidates across input scales (``solver.candidate_scales``, not in the paper): where the network at another input
scale puts a landmark's peak elsewhere (more than REFINE_RADIUS_PX from the landmark's native detection and from the
candidates of the scales before it) or detects a landmark the native input misses, that position joins the matches
as a further candidate of the landmark (:func:`candidates_apart`), weighted CANDIDATE_WEIGHT times its w = v^e, and
the pose solver's RANSAC keeps whichever agrees with the pose (its inliers hold at most one match a landmark, the
one the pose reprojects best: ``solve_pose(..., groups_D)``). Far from the training views the right scale of a
landmark's appearance is not always the native one, and no rule on the peaks picks the right candidate (landmarks
the native input misses and two other scales agree on are mostly wrong); the geometry does. Chosen on eight val
sessions, four of them far from the training views (docs/cpu_training.md, "Candidates across input scales").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

DETECTION_METHODS = ("window", "square_window", "quadratic", "global_centroid")
WINDOW_METHODS = ("window", "square_window")

# Official 3dv24 centroid denominator guard (``inference.py`` ``inference``); kept only in the compat method.
_OFFICIAL_CENTROID_EPS = 1e-4

#: How far (native network-input pixels) a detection at another input scale may lie from the native detection and
#: still refine it: half a cell at stride 8, so that another scale's peak on something else never moves a landmark.
REFINE_RADIUS_PX = 4.0

#: Factor on the weights w = v^e of the candidates across input scales: after the native detections in PROSAC's
#: order, and less in the refinement (0.25 and 0.5 measured alike on the far val sessions, 1.0 lost at 1-2 cm;
#: a throw-away diagnostic, before the one-match-a-landmark rule).
CANDIDATE_WEIGHT = 0.5


class DetectionInputError(ValueError):
    """Heatmaps or detection parameters are not of the expected form."""


@dataclass
class DetectionConfig:
    """How heatmaps become detections (Hydra keys ``solver.detection_threshold``, ``solver.window``,
    ``solver.detection_method``; the defaults are the paper's and the ``solver=prosac`` group's).

    Attributes:
        threshold: a landmark is detected iff its raw peak v > threshold (``"global_centroid"``: the official
            threshold on the zeroed and squared map, see the module docstring).
        window: side of the sub-pixel window in heatmap cells (odd; the window methods only).
        method: one of DETECTION_METHODS.
        refine_scales: input scales (factors of the network input size, > 0) whose detections refine the native
            ones' positions (module docstring); () = the native input only, as in the paper.
        candidate_scales: input scales whose detections apart from the native ones join the matches as further
            candidates (module docstring); () = none, as in the paper.
    """

    threshold: float = 0.3
    window: int = 17
    method: str = "window"
    refine_scales: tuple[float, ...] = ()
    candidate_scales: tuple[float, ...] = ()

    def __post_init__(self):
        for name in ("refine_scales", "candidate_scales"):
            scales = getattr(self, name)
            if isinstance(scales, Sequence) and not isinstance(scales, str):
                setattr(self, name, tuple(scales))  # a YAML / JSON list compares equal to its tuple

    def validate(self) -> None:
        """Raise DetectionInputError naming the first setting that is out of range."""
        if self.method not in DETECTION_METHODS:
            raise DetectionInputError(f"solver.detection_method must be one of {DETECTION_METHODS}, "
                                      f"got {self.method!r}")
        if not np.isfinite(self.threshold):
            raise DetectionInputError(f"solver.detection_threshold must be finite, got {self.threshold}")
        if self.method in WINDOW_METHODS and (int(self.window) != self.window or self.window < 1
                                              or self.window % 2 == 0):
            raise DetectionInputError(f"solver.window must be an odd positive integer (heatmap cells), "
                                      f"got {self.window}")
        for name in ("refine_scales", "candidate_scales"):
            scales = getattr(self, name)
            if not isinstance(scales, (list, tuple)) or not all(
                    isinstance(f, (int, float)) and not isinstance(f, bool) and np.isfinite(f) and f > 0
                    for f in scales):
                raise DetectionInputError(f"solver.{name} must be a list of input scales > 0 (e.g. [1.25, 1.5]; "
                                          f"[] for the native input only), got {scales!r}")
        if 1.0 in self.candidate_scales:
            raise DetectionInputError("solver.candidate_scales must not hold 1.0: the native input's detections "
                                      "are the matches already")


def scaled_input_size(image_size: tuple[int, int], scale: float, output_stride: int) -> tuple[int, int]:
    """(W, H) of the network input at ``scale`` times ``image_size`` (W, H), each rounded to a multiple of the
    output stride (at least one cell)."""
    return tuple(max(output_stride, int(round(side * scale / output_stride)) * output_stride) for side in image_size)


def refine_across_scales(uv_SBN2: np.ndarray, peak_SBN: np.ndarray, detected_SBN: np.ndarray,
                         radius_px: float = REFINE_RADIUS_PX) -> np.ndarray:
    """Positions of the native detections refined by the other input scales' (module docstring).

    Args:
        uv_SBN2: (S, B, N, 2) positions at each of S input scales, in NATIVE network-input pixels; scale 0 is the
            native input.
        peak_SBN: (S, B, N) raw peaks; detected_SBN: (S, B, N) bool.
        radius_px: a scale refines a landmark only if it detects it within this distance of the native position.

    Returns:
        (B, N, 2) float64: per landmark the peak-weighted mean of the positions of the scales that detect it within
        ``radius_px`` of the native detection (the native position where the native input does not detect it).
    """
    uv = np.asarray(uv_SBN2, np.float64)
    peak, detected = np.asarray(peak_SBN, np.float64), np.asarray(detected_SBN, bool)
    if uv.ndim != 4 or uv.shape[-1] != 2 or peak.shape != uv.shape[:3] or detected.shape != uv.shape[:3]:
        raise DetectionInputError(f"refine_across_scales needs uv (S, B, N, 2), peak and detected (S, B, N); got "
                                  f"{uv.shape}, {peak.shape}, {detected.shape}")
    near = detected & detected[:1] & (np.linalg.norm(uv - uv[:1], axis=-1) <= radius_px)
    weights = np.where(near, np.clip(peak, 0.0, None), 0.0)
    total = weights.sum(0)
    refined = (weights[..., None] * uv).sum(0) / np.where(total > 0, total, 1.0)[..., None]
    return np.where((total > 0)[..., None], refined, uv[0])


def candidates_apart(uv_CBN2: np.ndarray, detected_CBN: np.ndarray, native_uv_BN2: np.ndarray,
                     native_detected_BN: np.ndarray, radius_px: float = REFINE_RADIUS_PX) -> np.ndarray:
    """Which detections at the candidate scales become candidates (module docstring).

    Args:
        uv_CBN2: (C, B, N, 2) positions at each of C candidate scales, in NATIVE network-input pixels.
        detected_CBN: (C, B, N) bool, detected at that scale.
        native_uv_BN2, native_detected_BN: the native detections (B, N, 2), (B, N).
        radius_px: a detection within this distance of the native one or of an earlier candidate adds nothing.

    Returns:
        (C, B, N) bool: the detections kept as candidates, scale by scale in the given order.
    """
    uv, detected = np.asarray(uv_CBN2, np.float64), np.asarray(detected_CBN, bool)
    native_uv, native_detected = np.asarray(native_uv_BN2, np.float64), np.asarray(native_detected_BN, bool)
    if (uv.ndim != 4 or uv.shape[-1] != 2 or detected.shape != uv.shape[:3]
            or native_uv.shape != uv.shape[1:] or native_detected.shape != uv.shape[1:3]):
        raise DetectionInputError(f"candidates_apart needs uv (C, B, N, 2), detected (C, B, N), native uv (B, N, 2) "
                                  f"and detected (B, N); got {uv.shape}, {detected.shape}, {native_uv.shape}, "
                                  f"{native_detected.shape}")
    kept = np.zeros_like(detected)
    taken_uv, taken = [native_uv], [native_detected]
    for c in range(len(uv)):
        near = np.zeros(detected.shape[1:], bool)
        for other_uv, other in zip(taken_uv, taken, strict=True):
            near |= other & (np.linalg.norm(uv[c] - other_uv, axis=-1) <= radius_px)
        kept[c] = detected[c] & ~near
        taken_uv.append(uv[c]), taken.append(kept[c])
    return kept


def match_weights(peak, candidate, exponent: float) -> np.ndarray:
    """(K,) the solver weights of K matches: w = v^e (:func:`detection_weights`), times CANDIDATE_WEIGHT for the
    candidates across input scales (``candidate`` (K,) bool)."""
    return detection_weights(np.asarray(peak, np.float64), exponent) * np.where(candidate, CANDIDATE_WEIGHT, 1.0)


@dataclass(frozen=True)
class Detections:
    """Per-landmark detections of a batch; channel l is the model's l-th landmark.

    Attributes:
        peak: (B, L) raw heatmap peak value v (before any thresholding or squaring).
        uv: (B, L, 2) sub-pixel position (x, y) in INPUT-image pixels (heatmap cell * output stride).
        detected: (B, L) bool, whether the landmark counts as detected (see the module docstring).
    """

    peak: torch.Tensor
    uv: torch.Tensor
    detected: torch.Tensor

    def matches(self, image_index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The detected landmarks of one image as NumPy arrays.

        Returns:
            channels (K,) int64 heatmap channel of each detection, uv (K, 2) float64 input pixels,
            peak (K,) float64 raw peak values.
        """
        if not 0 <= image_index < self.peak.shape[0]:
            raise DetectionInputError(f"image_index must be in [0, {self.peak.shape[0]}), got {image_index}")
        detected = self.detected[image_index].detach().cpu().numpy()
        channels = np.flatnonzero(detected)
        uv = self.uv[image_index].detach().cpu().numpy().astype(np.float64)[channels]
        peak = self.peak[image_index].detach().cpu().numpy().astype(np.float64)[channels]
        return channels, uv, peak


def _validate(heatmaps, output_stride: float, threshold: float, window: int, method: str) -> torch.Tensor:
    if isinstance(heatmaps, np.ndarray):
        heatmaps = torch.from_numpy(heatmaps)
    if not isinstance(heatmaps, torch.Tensor):
        raise DetectionInputError(f"heatmaps must be a torch.Tensor (B, L, h, w), got "
                                  f"{type(heatmaps).__name__}")
    if heatmaps.ndim != 4 or min(heatmaps.shape) == 0:
        raise DetectionInputError(f"heatmaps must have shape (B, L, h, w) with no empty axis, got "
                                  f"{tuple(heatmaps.shape)}")
    if not heatmaps.is_floating_point():
        raise DetectionInputError(f"heatmaps must be a floating-point tensor, got {heatmaps.dtype}")
    if not output_stride > 0:
        raise DetectionInputError(f"output_stride must be > 0 (input pixels per heatmap cell), got "
                                  f"{output_stride}")
    DetectionConfig(threshold, window, method).validate()
    # Half-precision maps would quantise the coordinate sums; compute in float32 at least.
    return heatmaps if heatmaps.dtype == torch.float64 else heatmaps.float()


def _window_centroid(heat_BLHW: torch.Tensor, window: int, square: bool = False
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Peak value (B, L) and window-weighted sub-pixel cell position (B, L, 2) as (x, y). ``square``: the
    public SLD's border rule (one half-width for both axes, module docstring) instead of per-axis shrinking."""
    B, L, H, W = heat_BLHW.shape
    flat = heat_BLHW.reshape(B, L, H * W)
    peak, argmax = flat.max(dim=-1)  # (B, L)
    row, col = argmax // W, argmax % W
    r = window // 2
    # Half-widths shrunk at the borders so the window stays centred on the argmax: per axis, or (square) by
    # the distance to the nearest border for both axes.
    half_y = torch.minimum(torch.minimum(row, (H - 1) - row), torch.full_like(row, r))
    half_x = torch.minimum(torch.minimum(col, (W - 1) - col), torch.full_like(col, r))
    if square:
        half_y = half_x = torch.minimum(half_y, half_x)

    offsets = torch.arange(-r, r + 1, device=heat_BLHW.device)
    dy = offsets.view(1, 1, -1, 1)  # (1, 1, win, 1)
    dx = offsets.view(1, 1, 1, -1)  # (1, 1, 1, win)
    inside = (dy.abs() <= half_y[..., None, None]) & (dx.abs() <= half_x[..., None, None])  # (B, L, win, win)
    rows = (row[..., None, None] + dy).clamp(0, H - 1)
    cols = (col[..., None, None] + dx).clamp(0, W - 1)
    index = (rows * W + cols).reshape(B, L, -1)
    values = torch.gather(flat, 2, index).reshape(B, L, window, window)

    weights = values.clamp(min=0) * inside
    total = weights.sum(dim=(-2, -1))
    x = (weights * cols).sum(dim=(-2, -1))
    y = (weights * rows).sum(dim=(-2, -1))
    has_mass = total > 0
    # A map with no positive value in the window has no weighted mean: fall back to the argmax cell.
    safe_total = torch.where(has_mass, total, torch.ones_like(total))
    x = torch.where(has_mass, x / safe_total, col.to(x.dtype))
    y = torch.where(has_mass, y / safe_total, row.to(y.dtype))
    return peak, torch.stack([x, y], dim=-1)


# log-odds are taken of values clamped into [eps, 1 - eps]: a sigmoid output in float32 saturates near 1e-7
_LOGIT_EPS = 1e-6


def _quadratic_peak(heat_BLHW: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Peak value (B, L) and sub-pixel cell position (B, L, 2) as (x, y): per axis the vertex of the parabola
    through the log-odds at the argmax and its two neighbours (no shift on an axis where the argmax is at the
    border or the three values are not concave)."""
    B, L, H, W = heat_BLHW.shape
    flat = heat_BLHW.reshape(B, L, H * W)
    peak, argmax = flat.max(dim=-1)
    row, col = argmax // W, argmax % W
    p = heat_BLHW.clamp(_LOGIT_EPS, 1.0 - _LOGIT_EPS)
    logit = (p / (1.0 - p)).log().reshape(B, L, H * W)

    def vertex(centre: torch.Tensor, size: int, step: int) -> torch.Tensor:
        inner = (centre > 0) & (centre < size - 1)
        index = argmax[..., None] + step * torch.tensor([-1, 0, 1], device=argmax.device)
        a, b, c = torch.gather(logit, 2, index.clamp(0, H * W - 1)).unbind(-1)
        curvature = a - 2 * b + c
        concave = inner & (curvature < 0)
        shift = 0.5 * (a - c) / torch.where(concave, curvature, torch.full_like(curvature, -1.0))
        return centre.to(logit.dtype) + torch.where(concave, shift.clamp(-0.5, 0.5), torch.zeros_like(shift))

    return peak, torch.stack([vertex(col, W, 1), vertex(row, H, W)], dim=-1)


def _official_global_centroid(heat_BLHW: torch.Tensor, threshold: float):
    """Official 3dv24 detection (``inference.py`` ``inference``): peak v, detected flag, whole-map centroid (x, y)."""
    _, _, H, W = heat_BLHW.shape
    peak = heat_BLHW.amax(dim=(-2, -1))
    squared = torch.where(heat_BLHW > threshold, heat_BLHW, torch.zeros_like(heat_BLHW)) ** 2
    detected = squared.amax(dim=(-2, -1)) > threshold
    denominator = squared.sum(dim=(-2, -1)) + _OFFICIAL_CENTROID_EPS
    cols = torch.arange(W, device=heat_BLHW.device, dtype=heat_BLHW.dtype)
    rows = torch.arange(H, device=heat_BLHW.device, dtype=heat_BLHW.dtype)
    x = (squared.sum(dim=-2) * cols).sum(dim=-1) / denominator
    y = (squared.sum(dim=-1) * rows).sum(dim=-1) / denominator
    return peak, torch.stack([x, y], dim=-1), detected


@torch.no_grad()
def extract_detections(
    heatmaps,
    output_stride: float,
    threshold: float = DetectionConfig.threshold,
    window: int = DetectionConfig.window,
    method: str = DetectionConfig.method,
) -> Detections:
    """Detect every landmark of every image from its heatmap.

    Args:
        heatmaps: (B, L, h, w) raw network output at ``output_stride`` (torch; NumPy is converted).
        output_stride: input pixels per heatmap cell, ds (8 for SLD*, 4 for SLD).
        threshold: detection threshold on the raw peak v (``"window"``), or the official threshold on
            the zeroed-and-squared map (``"global_centroid"``, see the module docstring).
        window: side of the square patch in heatmap cells (odd), only for the window methods.
        method: ``"window"`` (paper), ``"square_window"`` (public SLD), ``"quadratic"`` or ``"global_centroid"``
            (official 3dv24 code).

    Returns:
        :class:`Detections` with ``uv`` in input-image pixels, on the device of ``heatmaps``.
    """
    heat = _validate(heatmaps, output_stride, threshold, window, method)
    if method in (*WINDOW_METHODS, "quadratic"):
        if method == "quadratic":
            peak, cell_xy = _quadratic_peak(heat)
        else:
            peak, cell_xy = _window_centroid(heat, int(window), square=(method == "square_window"))
        detected = peak > threshold
    else:
        peak, cell_xy, detected = _official_global_centroid(heat, threshold)
    return Detections(peak=peak, uv=cell_xy * output_stride, detected=detected)


def detection_weights(peak, exponent: float):
    """PnP weight of each detection, w = v ** e (paper "Weighted pose estimation"; e = 2 is best, Table 3).

    Args:
        peak: raw peak values v, any shape (torch tensor or NumPy array). Negative values count as 0.
        exponent: e >= 0; e = 0 gives all ones (the unweighted solver).

    Returns:
        Weights of the same shape and type as ``peak``.
    """
    if not exponent >= 0:
        raise DetectionInputError(f"weight exponent must be >= 0, got {exponent}")
    if isinstance(peak, torch.Tensor):
        if exponent == 0:
            return torch.ones_like(peak)
        return peak.clamp(min=0) ** exponent
    peak = np.asarray(peak, dtype=np.float64)
    if exponent == 0:
        return np.ones_like(peak)
    return np.clip(peak, 0.0, None) ** exponent
