"""Procedural surface textures (no downloads) and the texture atlas the renderer samples.

Every surface of the synthetic world gets its own texture image, made by one of the material functions in
:data:`MATERIALS` from its own random generator, so no two surfaces look alike (a landmark patch is
distinctive) while surfaces of one object share a palette (a cabinet is one wood). Textures are stored in
sRGB-like 8-bit values; :class:`TextureAtlas` converts them to linear albedo when it samples.

Texture images are indexed like the surface: column = u * texels_per_metre, row 0 at the top (v = V), so text
and posters stand upright on walls. The content is built to be rich in corners and blobs at the image scale
of a 640 px camera 1-4 m away (features of 1-30 cm): posters, text-like marks, grout, planks, labels, scuffs.
Drawing uses OpenCV (anti-aliased, deterministic); noise is band-limited value noise (no texel-scale hash
noise, which would alias).
"""

from __future__ import annotations

import colorsys
import math
import string

import cv2
import numpy as np

FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
         cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX)
_GLYPHS = string.ascii_uppercase + string.ascii_lowercase + string.digits


# ----------------------------------------------------------------------------------------------
# Noise and colour helpers
# ----------------------------------------------------------------------------------------------


def fractal_noise(rng: np.random.Generator, height: int, width: int, cell_px, octaves: int = 4,
                  gain: float = 0.5, min_cell_px: float = 2.0) -> np.ndarray:
    """Band-limited fractal value noise (H, W) float32 with zero mean and unit std.

    ``cell_px`` is the feature size of the coarsest octave in texels, a number or (along rows, along
    columns) for anisotropic noise (wood grain). Octaves finer than ``min_cell_px`` are skipped so the
    noise never carries texel-scale energy that would alias in the renderer.
    """
    cell_r, cell_c = (cell_px, cell_px) if np.isscalar(cell_px) else cell_px
    total = np.zeros((height, width), np.float32)
    for octave in range(octaves):
        cr, cc = cell_r / 2**octave, cell_c / 2**octave
        if min(cr, cc) < min_cell_px:
            break
        gh, gw = int(math.ceil(height / cr)) + 3, int(math.ceil(width / cc)) + 3
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(grid, (int(math.ceil(gw * cc)), int(math.ceil(gh * cr))), interpolation=cv2.INTER_CUBIC)
        oy, ox = int(rng.integers(0, max(1, up.shape[0] - height))), int(rng.integers(0, max(1, up.shape[1] - width)))
        total += up[oy:oy + height, ox:ox + width] * gain**octave
    std = float(total.std())
    return (total - total.mean()) / (std if std > 1e-8 else 1.0)


def hsv(h: float, s: float, v: float) -> np.ndarray:
    """HSV in [0, 1] -> RGB float (3,) in [0, 255]."""
    return np.array(colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))) * 255.0


def random_colour(rng: np.random.Generator, sat=(0.3, 0.9), val=(0.3, 0.95), hue=None) -> np.ndarray:
    h = rng.random() if hue is None else hue
    return hsv(h, rng.uniform(*sat), rng.uniform(*val))


def _bgr_free(colour) -> tuple[float, float, float]:
    """Colour tuple for cv2 drawing (our images are RGB throughout; cv2 only sees channel values)."""
    return tuple(float(c) for c in np.clip(colour, 0, 255))


def _to_u8(img_f: np.ndarray) -> np.ndarray:
    return np.clip(img_f + 0.5, 0, 255).astype(np.uint8)


def shaded_base(rng, height: int, width: int, colour, tpm: float, variation: float = 0.06,
                stain_m: float = 0.6, grain: float = 0.02) -> np.ndarray:
    """Uniform colour with low-frequency stains and fine roughness, float32 (H, W, 3) in [0, 255]."""
    stains = fractal_noise(rng, height, width, stain_m * tpm, octaves=4)
    fine = fractal_noise(rng, height, width, 6.0, octaves=2)
    shade = 1.0 + variation * stains + grain * fine
    tint = 1.0 + 0.3 * variation * fractal_noise(rng, height, width, 1.5 * stain_m * tpm, octaves=2)
    img = np.asarray(colour, np.float32)[None, None, :] * shade[..., None]
    img[..., 0] *= tint  # a slight colour drift, as real paint and plaster have
    return img


def alpha_blend(dst_u8: np.ndarray, src_u8: np.ndarray, alpha: float) -> None:
    """In place: dst = (1 - alpha) dst + alpha src."""
    cv2.addWeighted(src_u8, alpha, dst_u8, 1.0 - alpha, 0.0, dst=dst_u8)


# ----------------------------------------------------------------------------------------------
# Drawn elements
# ----------------------------------------------------------------------------------------------


def random_word(rng, lo: int = 2, hi: int = 9) -> str:
    return "".join(rng.choice(list(_GLYPHS), size=int(rng.integers(lo, hi + 1))))


def put_text(img: np.ndarray, text: str, x: float, y: float, height_px: float, colour, font: int,
             thickness: int = 1) -> int:
    """Draw text with its baseline-left at (x, y) and cap height ``height_px``; returns its width in px."""
    ref_h = cv2.getTextSize("H", font, 1.0, 1)[0][1]
    scale = max(height_px / ref_h, 0.05)
    cv2.putText(img, text, (int(x), int(y)), font, scale, _bgr_free(colour), max(1, thickness), cv2.LINE_AA)
    return int(cv2.getTextSize(text, font, scale, max(1, thickness))[0][0])


def text_block(img: np.ndarray, rng, x0: int, y0: int, x1: int, y1: int, line_px: float, colour,
               font: int | None = None, justify: bool = False) -> None:
    """Fill a box with lines of random words (text-like marks at several scales)."""
    font = FONTS[int(rng.integers(0, len(FONTS)))] if font is None else font
    thick = max(1, int(round(line_px / 9)))
    y = y0 + line_px
    while y <= y1:
        x = x0 + (0 if justify else rng.integers(0, max(1, int(line_px))))
        while x < x1 - line_px:
            word = random_word(rng, 1, 8)
            w = cv2.getTextSize(word, font, max(line_px / cv2.getTextSize("H", font, 1.0, 1)[0][1], 0.05), thick)[0][0]
            if x + w > x1:
                break
            put_text(img, word, x, y, line_px, colour, font, thick)
            x += w + line_px * rng.uniform(0.4, 1.0)
        y += line_px * rng.uniform(1.5, 2.1)


def random_shapes(img: np.ndarray, rng, x0: int, y0: int, x1: int, y1: int, count: int, size_px: tuple,
                  palette: list | None = None) -> None:
    """Filled and outlined circles, rectangles, triangles and ellipses (blob- and corner-rich)."""
    for _ in range(count):
        c = palette[int(rng.integers(0, len(palette)))] if palette else random_colour(rng)
        cx, cy = rng.uniform(x0, max(x1, x0 + 1)), rng.uniform(y0, max(y1, y0 + 1))
        r = rng.uniform(size_px[0], max(size_px[1], size_px[0] + 1e-3))
        fill = -1 if rng.random() < 0.7 else max(1, int(r / 6))
        kind = int(rng.integers(0, 4))
        if kind == 0:
            cv2.circle(img, (int(cx), int(cy)), max(1, int(r)), _bgr_free(c), fill, cv2.LINE_AA)
        elif kind == 1:
            w, h = r * rng.uniform(0.5, 2.0), r * rng.uniform(0.5, 2.0)
            cv2.rectangle(img, (int(cx - w / 2), int(cy - h / 2)), (int(cx + w / 2), int(cy + h / 2)),
                          _bgr_free(c), fill, cv2.LINE_AA)
        elif kind == 2:
            ang = rng.uniform(0, 2 * np.pi) + np.array([0, 2.1, 4.2]) + rng.uniform(-0.4, 0.4, 3)
            pts = np.stack([cx + r * np.cos(ang), cy + r * np.sin(ang)], 1).astype(np.int32)
            if fill < 0:
                cv2.fillPoly(img, [pts], _bgr_free(c), cv2.LINE_AA)
            else:
                cv2.polylines(img, [pts], True, _bgr_free(c), fill, cv2.LINE_AA)
        else:
            axes = (max(1, int(r)), max(1, int(r * rng.uniform(0.3, 0.8))))
            cv2.ellipse(img, (int(cx), int(cy)), axes, rng.uniform(0, 180), 0, 360, _bgr_free(c), fill, cv2.LINE_AA)


def barcode(img: np.ndarray, rng, x0: int, y0: int, w: int, h: int) -> None:
    x = x0
    while x < x0 + w:
        bw = int(rng.integers(1, 4))
        if rng.random() < 0.55:
            img[y0:y0 + h, x:min(x + bw, x0 + w)] = 20
        x += bw


def poster(rng, w: int, h: int, tpm: float) -> np.ndarray:
    """A poster / picture / notice (uint8, h x w x 3): one of several layouts with shapes and text marks."""
    layout = int(rng.integers(0, 5))
    bg = random_colour(rng, sat=(0.0, 0.5), val=(0.75, 1.0)) if layout != 2 else random_colour(rng)
    img = _to_u8(shaded_base(rng, h, w, bg, tpm, variation=0.03, stain_m=0.3))
    ink = random_colour(rng, sat=(0.5, 1.0), val=(0.05, 0.5))
    m = max(1, min(int(0.04 * min(w, h)), min(w, h) // 4))  # margin, also for tiny (low-resolution) posters
    if layout == 0:  # shapes poster with a title
        random_shapes(img, rng, m, m, w - m, h - m, int(rng.integers(6, 16)), (0.04 * tpm, 0.15 * tpm))
        put_text(img, random_word(rng, 3, 8), m, h - m, max(6, 0.06 * tpm), ink, FONTS[int(rng.integers(0, 4))], 2)
    elif layout == 1:  # text notice with a headline
        put_text(img, random_word(rng, 3, 7).upper(), m, m + 0.07 * tpm, 0.07 * tpm, ink, FONTS[0], 2)
        text_block(img, rng, m, int(m + 0.1 * tpm), w - m, h - m, max(5.0, 0.025 * tpm * rng.uniform(0.8, 1.6)),
                   ink)
    elif layout == 2:  # "photo": blobs of colour
        field = np.stack([fractal_noise(rng, h, w, 0.12 * tpm, octaves=3) for _ in range(3)], -1)
        img = _to_u8(127 + 60 * field)
        random_shapes(img, rng, 0, 0, w, h, int(rng.integers(3, 8)), (0.03 * tpm, 0.1 * tpm))
        cv2.rectangle(img, (0, 0), (w - 1, h - 1), (245, 245, 240), max(2, m // 2))
    elif layout == 3:  # chart / table with grid lines and numbers
        rows, cols = int(rng.integers(4, 9)), int(rng.integers(3, 7))
        for i in range(rows + 1):
            y = int(m + i * (h - 2 * m) / rows)
            cv2.line(img, (m, y), (w - m, y), _bgr_free(ink), 1, cv2.LINE_AA)
        for j in range(cols + 1):
            x = int(m + j * (w - 2 * m) / cols)
            cv2.line(img, (x, m), (x, h - m), _bgr_free(ink), 1, cv2.LINE_AA)
        cell_h = (h - 2 * m) / rows
        for i in range(rows):
            for j in range(cols):
                if rng.random() < 0.8:
                    put_text(img, str(int(rng.integers(1, 999))), m + j * (w - 2 * m) / cols + 2,
                             m + (i + 0.75) * cell_h, 0.45 * cell_h, ink, FONTS[0])
    else:  # bar chart / calendar-like blocks
        n = int(rng.integers(4, 10))
        for i in range(n):
            bh = rng.uniform(0.2, 0.8) * (h - 2 * m)
            x = int(m + i * (w - 2 * m) / n)
            cv2.rectangle(img, (x + 1, int(h - m - bh)), (int(x + 0.7 * (w - 2 * m) / n), h - m),
                          _bgr_free(random_colour(rng)), -1, cv2.LINE_AA)
        put_text(img, random_word(rng, 4, 9), m, m + 0.05 * tpm, 0.05 * tpm, ink, FONTS[1], 1)
    frame = random_colour(rng, sat=(0, 0.3), val=(0.05, 0.9))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), _bgr_free(frame), max(1, int(0.012 * tpm)), cv2.LINE_AA)
    return img


def place_rects(rng, W: int, H: int, sizes: list[tuple[int, int]], v_band: tuple[int, int],
                taken: list | None = None, gap: int = 4, tries: int = 30) -> list[tuple[int, int, int, int]]:
    """Rejection-place rectangles (w, h) without overlap inside rows ``v_band``; returns (x, y, w, h)."""
    taken = [] if taken is None else taken
    out = []
    for w, h in sizes:
        if w < 4 or h < 4 or w >= W - 2 or h >= v_band[1] - v_band[0] - 2:
            continue
        for _ in range(tries):
            x = int(rng.integers(1, W - w - 1))
            y = int(rng.integers(v_band[0], v_band[1] - h))
            if all(x + w + gap <= a or a + c + gap <= x or y + h + gap <= b or b + d + gap <= y
                   for a, b, c, d in taken):
                taken.append((x, y, w, h))
                out.append((x, y, w, h))
                break
    return out


def paste(img: np.ndarray, patch: np.ndarray, x: int, y: int) -> None:
    h, w = patch.shape[:2]
    img[y:y + h, x:x + w] = patch


def scatter_marks(img: np.ndarray, rng, tpm: float, density_per_m2: float, dark: bool = True) -> None:
    """Scuffs, dots, small stickers and scribbles, semi-transparent (the grime of a lived-in room)."""
    H, W = img.shape[:2]
    n = int(rng.poisson(density_per_m2 * W * H / tpm**2))
    overlay = img.copy()
    for _ in range(n):
        x, y = rng.uniform(0, W), rng.uniform(0, H)
        kind = rng.random()
        c = rng.uniform(20, 90) if dark else rng.uniform(170, 250)
        col = (c * rng.uniform(0.8, 1.2), c, c * rng.uniform(0.8, 1.1))
        if kind < 0.35:  # scuff
            L = rng.uniform(0.02, 0.12) * tpm
            a = rng.uniform(0, np.pi)
            cv2.line(overlay, (int(x), int(y)), (int(x + L * np.cos(a)), int(y + L * np.sin(a))), _bgr_free(col),
                     max(1, int(rng.uniform(0.002, 0.008) * tpm)), cv2.LINE_AA)
        elif kind < 0.6:  # dot / blob
            cv2.circle(overlay, (int(x), int(y)), max(1, int(rng.uniform(0.004, 0.025) * tpm)), _bgr_free(col), -1,
                       cv2.LINE_AA)
        elif kind < 0.8:  # scribble
            pts = np.cumsum(rng.normal(0, 0.015 * tpm, (int(rng.integers(3, 8)), 2)), 0) + [x, y]
            cv2.polylines(overlay, [pts.astype(np.int32)], False, _bgr_free(col), 1, cv2.LINE_AA)
        else:  # small sticker with a mark
            s = rng.uniform(0.025, 0.07) * tpm
            sc = random_colour(rng, sat=(0.2, 0.9), val=(0.6, 1.0))
            cv2.rectangle(overlay, (int(x), int(y)), (int(x + s), int(y + 0.7 * s)), _bgr_free(sc), -1, cv2.LINE_AA)
            cv2.circle(overlay, (int(x + s / 2), int(y + 0.35 * s)), max(1, int(s / 5)), _bgr_free(col), -1,
                       cv2.LINE_AA)
    alpha_blend(img, overlay, 0.75)


# ----------------------------------------------------------------------------------------------
# Materials: f(rng, width_px, height_px, texels_per_metre, detail, params) -> uint8 (H, W, 3)
# ----------------------------------------------------------------------------------------------


def _wall_decor(img: np.ndarray, rng, tpm: float, detail: float, coverage: float, posters: float = 1.0) -> None:
    """Posters, frames, notes, a clock, switches and sockets on a wall texture, in place. ``posters`` scales the
    number of posters and notes (config poster_density)."""
    H, W = img.shape[:2]
    area = W * H / tpm**2
    n_posters = int(rng.poisson(max(0.5 * posters, coverage * detail * posters * area / 0.35)))
    sizes = [(int(rng.uniform(0.25, 0.9) * tpm), int(rng.uniform(0.3, 1.1) * tpm)) for _ in range(n_posters)]
    band = (int(max(0, H - 2.15 * tpm)), int(max(1, H - 0.55 * tpm)))  # 0.55 m .. 2.15 m above the floor
    taken: list = []
    for x, y, w, h in place_rects(rng, W, H, sizes, band, taken):
        paste(img, poster(rng, w, h, tpm), x, y)
    notes = [(int(rng.uniform(0.06, 0.12) * tpm),) * 2 for _ in range(int(rng.poisson(4 * detail * posters)))]
    for x, y, w, h in place_rects(rng, W, H, notes, band, taken):
        note = _to_u8(shaded_base(rng, h, w, random_colour(rng, (0.3, 0.8), (0.8, 1.0)), tpm, 0.03, 0.1))
        text_block(note, rng, 1, 1, w - 1, h - 1, max(3.0, 0.012 * tpm), (40, 40, 60))
        paste(img, note, x, y)
    if rng.random() < 0.5 * detail:  # wall clock: a strong blob with ticks
        r = int(rng.uniform(0.12, 0.2) * tpm)
        cx, cy = int(rng.uniform(r + 2, max(r + 3, W - r - 2))), int(max(r + 1, H - 1.9 * tpm))
        cv2.circle(img, (cx, cy), r, (245, 245, 240), -1, cv2.LINE_AA)
        cv2.circle(img, (cx, cy), r, (30, 30, 30), max(2, r // 12), cv2.LINE_AA)
        for k in range(12):
            a = k * np.pi / 6
            cv2.line(img, (int(cx + 0.8 * r * np.cos(a)), int(cy + 0.8 * r * np.sin(a))),
                     (int(cx + 0.92 * r * np.cos(a)), int(cy + 0.92 * r * np.sin(a))), (20, 20, 20), 2, cv2.LINE_AA)
        for L, a in ((0.5, rng.uniform(0, 2 * np.pi)), (0.75, rng.uniform(0, 2 * np.pi))):
            cv2.line(img, (cx, cy), (int(cx + L * r * np.cos(a)), int(cy + L * r * np.sin(a))), (10, 10, 10),
                     max(1, r // 15), cv2.LINE_AA)
    for height_m in (0.3, 1.1):  # sockets and switches
        for _ in range(int(rng.integers(0, 3))):
            s = int(0.08 * tpm)
            x, y = int(rng.uniform(2, max(3, W - s - 2))), int(H - height_m * tpm)
            cv2.rectangle(img, (x, y), (x + s, y + s), (235, 235, 228), -1, cv2.LINE_AA)
            cv2.rectangle(img, (x, y), (x + s, y + s), (120, 120, 120), 1, cv2.LINE_AA)
            cv2.circle(img, (x + s // 3, y + s // 2), max(1, s // 10), (40, 40, 40), -1, cv2.LINE_AA)
            cv2.circle(img, (x + 2 * s // 3, y + s // 2), max(1, s // 10), (40, 40, 40), -1, cv2.LINE_AA)


def _baseboard(img: np.ndarray, rng, tpm: float) -> None:
    H = img.shape[0]
    h = int(rng.uniform(0.06, 0.12) * tpm)
    colour = random_colour(rng, sat=(0, 0.3), val=(0.2, 0.95))
    img[H - h:] = _to_u8(shaded_base(rng, h, img.shape[1], colour, tpm, 0.05, 0.3))
    img[H - h:H - h + max(1, h // 10)] = np.clip(colour * 0.6, 0, 255).astype(np.uint8)


def painted_wall(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    """Paint with marks and wall decor; ``params["plain"]`` (config plain_wall_fraction): the paint's faint
    shading and the baseboard only."""
    img = _to_u8(shaded_base(rng, H, W, params["colour"], tpm, variation=0.07, stain_m=0.7))
    if not params.get("plain"):
        scatter_marks(img, rng, tpm, 25 * detail)
        _wall_decor(img, rng, tpm, detail, coverage=0.4, posters=params.get("posters", 1.0))
    _baseboard(img, rng, tpm)
    return img


def brick_wall(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    bw, bh, mortar = 0.215 * tpm, 0.065 * tpm, max(1.0, 0.01 * tpm)
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float32)
    course = np.floor(rows / (bh + mortar))
    shift = (course % 2) * 0.5 * (bw + mortar)
    brick_col = np.floor((cols + shift) / (bw + mortar))
    in_mortar = ((rows % (bh + mortar)) < mortar) | (((cols + shift) % (bw + mortar)) < mortar)
    brick_id = (course * 1009 + brick_col).astype(np.int64)
    ids, inverse = np.unique(brick_id, return_inverse=True)
    tone = rng.uniform(0.75, 1.2, len(ids)).astype(np.float32)[inverse.reshape(H, W)]
    base = np.asarray(params["colour"], np.float32)
    img = base[None, None] * tone[..., None] * (1 + 0.08 * fractal_noise(rng, H, W, 0.05 * tpm, 3))[..., None]
    img[in_mortar] = np.asarray(params.get("mortar", (190, 185, 175)), np.float32)
    img = _to_u8(img)
    scatter_marks(img, rng, tpm, 10 * detail)
    _wall_decor(img, rng, tpm, detail, coverage=0.2, posters=params.get("posters", 1.0))
    return img


def wallpaper(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    img = _to_u8(shaded_base(rng, H, W, params["colour"], tpm, variation=0.05, stain_m=0.8))
    motif = [random_colour(rng, (0.3, 0.8), (0.3, 0.8)) for _ in range(3)]
    n = int(W * H / tpm**2 * 60 * detail)  # scattered, not tiled: no exact repeats
    random_shapes(img, rng, 0, 0, W, H, n, (0.01 * tpm, 0.04 * tpm), palette=motif)
    scatter_marks(img, rng, tpm, 10 * detail)
    _wall_decor(img, rng, tpm, detail, coverage=0.3, posters=params.get("posters", 1.0))
    _baseboard(img, rng, tpm)
    return img


def wood(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    """Wood grain along u (columns), with knots; ``params['panels']`` adds cabinet doors/drawers."""
    ring = params.get("ring_m", 0.012) * tpm
    warp = fractal_noise(rng, H, W, (0.05 * tpm, 0.6 * tpm), octaves=3)
    fibres = fractal_noise(rng, H, W, (2.0, 0.1 * tpm), octaves=2)
    rows = np.arange(H, dtype=np.float32)[:, None]
    g = 0.5 + 0.5 * np.sin(2 * np.pi * (rows / ring + 1.5 * warp))
    g = g**3 + 0.15 * fibres
    light, dark = np.asarray(params["colour"], np.float32), np.asarray(params["colour"], np.float32) * 0.62
    img = light[None, None] * (1 - g[..., None]) + dark[None, None] * g[..., None]
    img *= (1 + 0.06 * fractal_noise(rng, H, W, 0.3 * tpm, 3))[..., None]
    img = _to_u8(img)
    for _ in range(int(rng.poisson(max(0.3, 2.0 * W * H / tpm**2)))):  # knots
        cx, cy = int(rng.uniform(0, W)), int(rng.uniform(0, H))
        a = int(rng.uniform(0.01, 0.03) * tpm)
        cv2.ellipse(img, (cx, cy), (max(2, 2 * a), max(1, a)), 0, 0, 360, _bgr_free(dark * 0.7), -1, cv2.LINE_AA)
        cv2.ellipse(img, (cx, cy), (max(3, 3 * a), max(2, int(1.6 * a))), 0, 0, 360, _bgr_free(dark), 1, cv2.LINE_AA)
    if params.get("panels"):
        _cabinet_fronts(img, rng, tpm, dark)
    scatter_marks(img, rng, tpm, 6 * detail)
    return img


def _cabinet_fronts(img: np.ndarray, rng, tpm: float, line_colour) -> None:
    """Door / drawer seams, handles and a label or two (the front of a cabinet)."""
    H, W = img.shape[:2]
    n_cols = max(1, int(round(W / (rng.uniform(0.35, 0.6) * tpm))))
    n_rows = max(1, int(round(H / (rng.uniform(0.25, 0.8) * tpm))))
    seam = _bgr_free(np.asarray(line_colour) * 0.5)
    for j in range(n_cols + 1):
        x = int(j * (W - 1) / n_cols)
        cv2.line(img, (x, 0), (x, H - 1), seam, max(1, int(0.004 * tpm)), cv2.LINE_AA)
    for i in range(n_rows + 1):
        y = int(i * (H - 1) / n_rows)
        cv2.line(img, (0, y), (W - 1, y), seam, max(1, int(0.004 * tpm)), cv2.LINE_AA)
    handle = random_colour(rng, sat=(0, 0.2), val=(0.2, 0.9))
    for i in range(n_rows):
        for j in range(n_cols):
            cx = int((j + 0.5) * W / n_cols + rng.uniform(-0.05, 0.05) * W / n_cols)
            cy = int((i + 0.2) * H / n_rows)
            hw = int(rng.uniform(0.03, 0.08) * tpm)
            cv2.rectangle(img, (cx - hw, cy - 2), (cx + hw, cy + 2), _bgr_free(handle), -1, cv2.LINE_AA)
            if rng.random() < 0.25:
                lab = np.full((int(0.05 * tpm), int(0.1 * tpm), 3), 240, np.uint8)
                text_block(lab, rng, 1, 0, lab.shape[1] - 1, lab.shape[0] - 1, max(3.0, 0.012 * tpm), (20, 20, 20))
                y = min(H - lab.shape[0], cy + 6)
                x = min(W - lab.shape[1], max(0, cx - lab.shape[1] // 2))
                paste(img, lab, x, y)


def painted_metal(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    img = _to_u8(shaded_base(rng, H, W, params["colour"], tpm, variation=0.05, stain_m=0.4))
    overlay = img.copy()
    for _ in range(int(rng.poisson(30 * W * H / tpm**2))):  # scratches
        x, y = rng.uniform(0, W), rng.uniform(0, H)
        a, L = rng.uniform(0, np.pi), rng.uniform(0.02, 0.15) * tpm
        cv2.line(overlay, (int(x), int(y)), (int(x + L * np.cos(a)), int(y + L * np.sin(a))), (225, 225, 225), 1,
                 cv2.LINE_AA)
    alpha_blend(img, overlay, 0.5)
    if params.get("panels"):
        _cabinet_fronts(img, rng, tpm, np.asarray(params["colour"]) * 0.7)
    sizes = [(int(rng.uniform(0.08, 0.25) * tpm), int(rng.uniform(0.05, 0.15) * tpm))
             for _ in range(int(rng.poisson(max(0.5, 3 * detail * W * H / tpm**2))))]
    for x, y, w, h in place_rects(rng, W, H, sizes, (1, H - 1)):
        paste(img, poster(rng, w, h, tpm), x, y)
    return img


def fabric(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    """Plaid / tweed: coloured stripes along u and v plus a coarse weave, seams and stains."""
    base = np.asarray(params["colour"], np.float32)
    img = np.broadcast_to(base, (H, W, 3)).astype(np.float32).copy()
    for axis in (0, 1):
        n = H if axis == 0 else W
        pos = 0.0
        while pos < n:
            width = rng.uniform(0.005, 0.05) * tpm
            if rng.random() < 0.5:
                col = random_colour(rng, (0.2, 0.8), (0.2, 0.9))
                sl = slice(int(pos), int(pos + width))
                if axis == 0:
                    img[sl] = 0.5 * img[sl] + 0.5 * col
                else:
                    img[:, sl] = 0.5 * img[:, sl] + 0.5 * col
            pos += width + rng.uniform(0.01, 0.08) * tpm
    period = max(3.0, 0.01 * tpm)
    r, c = np.mgrid[0:H, 0:W].astype(np.float32)
    weave = np.sin(2 * np.pi * r / period) * np.sin(2 * np.pi * c / period)
    img *= (1 + 0.06 * weave + 0.05 * fractal_noise(rng, H, W, 0.2 * tpm, 3))[..., None]
    img = _to_u8(img)
    scatter_marks(img, rng, tpm, 8 * detail)
    return img


def cardboard(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    img = _to_u8(shaded_base(rng, H, W, params["colour"], tpm, variation=0.06, stain_m=0.2))
    if rng.random() < 0.8:  # packing tape across the middle
        t = int(0.05 * tpm)
        y = H // 2 - t // 2
        tape = img[y:y + t].astype(np.float32) * 0.7 + 0.3 * np.array([230, 210, 160])
        img[y:y + t] = _to_u8(tape)
    for _ in range(int(rng.integers(1, 3))):  # printed label with text and a barcode
        w, h = int(rng.uniform(0.1, 0.22) * tpm), int(rng.uniform(0.06, 0.14) * tpm)
        if w >= W - 2 or h >= H - 2:
            continue
        lab = np.full((h, w, 3), 242, np.uint8)
        text_block(lab, rng, 2, 1, w - 2, h // 2, max(3.0, 0.012 * tpm), (15, 15, 15), justify=True)
        barcode(lab, rng, 2, h // 2 + 2, w - 4, max(2, h // 2 - 4))
        paste(img, lab, int(rng.integers(1, W - w - 1)), int(rng.integers(1, H - h - 1)))
    ink = random_colour(rng, sat=(0.5, 1), val=(0.1, 0.5))
    for _ in range(int(rng.integers(1, 4))):  # arrows / handling symbols / big print
        x, y = rng.uniform(0.1, 0.9) * W, rng.uniform(0.1, 0.9) * H
        s = rng.uniform(0.03, 0.08) * tpm
        if rng.random() < 0.5:
            cv2.arrowedLine(img, (int(x), int(y + s)), (int(x), int(y - s)), _bgr_free(ink), max(1, int(s / 6)),
                            cv2.LINE_AA, 0, 0.4)
        else:
            put_text(img, random_word(rng, 2, 5).upper(), x, y, s, ink, FONTS[0], max(1, int(s / 8)))
    scatter_marks(img, rng, tpm, 6 * detail)
    return img


def book(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    """A book spine / cover: solid colour, bands and a title written along the longer side."""
    colour = params["colour"]
    img = _to_u8(shaded_base(rng, H, W, colour, tpm, variation=0.04, stain_m=0.1))
    ink = (240, 235, 220) if np.mean(colour) < 128 else (20, 20, 30)
    vertical = H > W
    canvas = np.ascontiguousarray(np.rot90(img)) if vertical else img
    ch, cw = canvas.shape[:2]
    for _ in range(int(rng.integers(0, 3))):
        x = int(rng.uniform(0.05, 0.95) * cw)
        cv2.line(canvas, (x, 0), (x, ch - 1), ink, max(1, int(0.003 * tpm)), cv2.LINE_AA)
    put_text(canvas, random_word(rng, 3, 10), rng.uniform(0.1, 0.3) * cw, 0.5 * ch + 0.3 * 0.5 * ch,
             max(3.0, 0.45 * ch), ink, FONTS[int(rng.integers(0, 4))])
    return np.ascontiguousarray(np.rot90(canvas, -1)) if vertical else canvas


def tiles(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    """Floor tiles with grout, per-tile tone and marble veins, chips and dirt."""
    size = params["tile_m"] * tpm
    grout = max(1.0, params.get("grout_m", 0.006) * tpm)
    r, c = np.mgrid[0:H, 0:W].astype(np.float32)
    oy, ox = rng.uniform(0, size, 2)
    ti, tj = np.floor((r + oy) / size), np.floor((c + ox) / size)
    in_grout = (((r + oy) % size) < grout) | (((c + ox) % size) < grout)
    tid = (ti * 7919 + tj).astype(np.int64)
    ids, inverse = np.unique(tid, return_inverse=True)
    tone = rng.uniform(0.82, 1.15, len(ids)).astype(np.float32)[inverse.reshape(H, W)]
    veins = np.abs(fractal_noise(rng, H, W, 0.15 * tpm, 4))
    vein_dark = np.clip(1.0 - 0.35 * np.exp(-veins / 0.08), 0.6, 1.0)
    img = np.asarray(params["colour"], np.float32)[None, None] * (tone * vein_dark)[..., None]
    img[in_grout] = np.asarray(params.get("grout", (90, 85, 80)), np.float32)
    img *= (1 + 0.05 * fractal_noise(rng, H, W, 0.8 * tpm, 3))[..., None]  # dirt
    img = _to_u8(img)
    scatter_marks(img, rng, tpm, 12 * detail)
    return img


def planks(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    """Wooden floor: staggered planks along u, each with its own tone and grain."""
    pw = params["plank_m"] * tpm
    rows = np.arange(H, dtype=np.float32)[:, None].repeat(W, 1)
    cols = np.arange(W, dtype=np.float32)[None, :].repeat(H, 0)
    row_id = np.floor(rows / pw).astype(np.int64)
    n_rows = int(row_id.max()) + 1
    plank_id = np.zeros((H, W), np.int64)
    seams = np.zeros((H, W), bool)
    for k in range(n_rows):  # random plank lengths per row: ends are corners
        ends = np.cumsum(rng.uniform(0.6, 1.8, 40) * tpm) - rng.uniform(0, 1.2 * tpm)
        sel = row_id == k
        plank_id[sel] = k * 100 + np.searchsorted(ends, cols[sel])
        seams[sel] |= np.isin(np.floor(cols[sel]).astype(np.int64), np.floor(ends).astype(np.int64))
    seams |= (rows % pw) < max(1.0, 0.003 * tpm)
    ids, inverse = np.unique(plank_id, return_inverse=True)
    inverse = inverse.reshape(H, W)
    tone = rng.uniform(0.8, 1.2, len(ids)).astype(np.float32)[inverse]
    ca, sa = np.cos(rng.uniform(0, 2 * np.pi, len(ids))), np.sin(rng.uniform(0, 2 * np.pi, len(ids)))
    wa = fractal_noise(rng, H, W, (0.05 * tpm, 0.7 * tpm), 3)
    wb = fractal_noise(rng, H, W, (0.05 * tpm, 0.7 * tpm), 3)
    warp = wa * ca.astype(np.float32)[inverse] + wb * sa.astype(np.float32)[inverse]
    g = (0.5 + 0.5 * np.sin(2 * np.pi * (rows / (0.01 * tpm) + 1.5 * warp))) ** 3
    light = np.asarray(params["colour"], np.float32)
    img = (light[None, None] * (1 - 0.35 * g[..., None])) * tone[..., None]
    img[seams] *= 0.45
    img = _to_u8(img)
    scatter_marks(img, rng, tpm, 10 * detail)
    return img


def carpet(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    img = _to_u8(shaded_base(rng, H, W, params["colour"], tpm, variation=0.08, stain_m=0.5, grain=0.05))
    motif = [random_colour(rng, (0.3, 0.9), (0.2, 0.8)) for _ in range(3)]
    step = rng.uniform(0.12, 0.25) * tpm
    for y in np.arange(step / 2, H, step):  # jittered diamond motifs
        for x in np.arange(step / 2, W, step):
            cx, cy = x + rng.normal(0, 0.1 * step), y + rng.normal(0, 0.1 * step)
            s = step * rng.uniform(0.15, 0.35)
            pts = np.array([[cx, cy - s], [cx + s, cy], [cx, cy + s], [cx - s, cy]], np.int32)
            cv2.fillPoly(img, [pts], _bgr_free(motif[int(rng.integers(0, 3))]), cv2.LINE_AA)
    scatter_marks(img, rng, tpm, 10 * detail)
    return img


def ceiling(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    """Acoustic ceiling tiles: T-bar grid, fissured speckle, water stains; ``params["plain"]``: plain paint."""
    img = _to_u8(shaded_base(rng, H, W, params["colour"], tpm, variation=0.05, stain_m=0.5))
    if params.get("plain"):
        return img
    speck = fractal_noise(rng, H, W, 3.0, 2)
    img[speck > 2.0] = (img[speck > 2.0] * 0.6).astype(np.uint8)
    size = 0.6 * tpm
    bar = _bgr_free(np.asarray(params["colour"]) * 0.8)
    for y in np.arange(rng.uniform(0, size), H, size):
        cv2.line(img, (0, int(y)), (W - 1, int(y)), bar, max(1, int(0.02 * tpm)), cv2.LINE_AA)
    for x in np.arange(rng.uniform(0, size), W, size):
        cv2.line(img, (int(x), 0), (int(x), H - 1), bar, max(1, int(0.02 * tpm)), cv2.LINE_AA)
    scatter_marks(img, rng, tpm, 5 * detail)
    return img


def concrete(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    img = _to_u8(shaded_base(rng, H, W, params["colour"], tpm, variation=0.1, stain_m=0.4, grain=0.05))
    for _ in range(int(rng.poisson(80 * W * H / tpm**2))):  # pores
        cv2.circle(img, (int(rng.uniform(0, W)), int(rng.uniform(0, H))), max(1, int(rng.uniform(0.002, 0.006) * tpm)),
                   _bgr_free(np.asarray(params["colour"]) * 0.5), -1, cv2.LINE_AA)
    for y in np.arange(0.5 * tpm, H, rng.uniform(0.6, 1.2) * tpm):  # formwork lines
        cv2.line(img, (0, int(y)), (W - 1, int(y)), _bgr_free(np.asarray(params["colour"]) * 0.75), 1, cv2.LINE_AA)
    scatter_marks(img, rng, tpm, 15 * detail)
    sizes = [(int(rng.uniform(0.12, 0.3) * tpm), int(rng.uniform(0.15, 0.4) * tpm))
             for _ in range(int(rng.poisson(max(0.5, 1.5 * detail * W * H / tpm**2))))]
    for x, y, w, h in place_rects(rng, W, H, sizes, (int(max(0, H - 2.0 * tpm)), int(max(2, H - 0.8 * tpm)))):
        paste(img, poster(rng, w, h, tpm), x, y)
    return img


def window(rng, W: int, H: int, tpm: float, detail: float, params: dict) -> np.ndarray:
    """A window seen from inside: bright panes (rendered as emitters, see render.py) in a frame with mullions."""
    img = _to_u8(shaded_base(rng, H, W, (236, 240, 245), tpm, variation=0.03, stain_m=0.5))
    frame = _bgr_free(params.get("colour", (235, 235, 230)))
    t = max(2, int(0.05 * tpm))
    cv2.rectangle(img, (0, 0), (W - 1, H - 1), frame, t)
    n_cols = max(1, int(round(W / (0.6 * tpm))))
    for k in range(1, n_cols):
        x = int(k * W / n_cols)
        cv2.line(img, (x, 0), (x, H - 1), frame, max(1, t // 2))
    cv2.line(img, (0, int(0.35 * H)), (W - 1, int(0.35 * H)), frame, max(1, t // 2))
    return img


MATERIALS = {
    "painted_wall": painted_wall,
    "brick_wall": brick_wall,
    "wallpaper": wallpaper,
    "wood": wood,
    "painted_metal": painted_metal,
    "fabric": fabric,
    "cardboard": cardboard,
    "book": book,
    "tiles": tiles,
    "planks": planks,
    "carpet": carpet,
    "ceiling": ceiling,
    "concrete": concrete,
    "window": window,
}


def make_texture(material: str, size_uv_m: tuple[float, float], tpm: float, detail: float, params: dict,
                 rng: np.random.Generator) -> np.ndarray:
    """Texture image (rows, cols, 3) uint8 for a surface of ``size_uv_m`` metres (u along cols, v up)."""
    if material not in MATERIALS:
        raise ValueError(f"unknown material {material!r}; expected one of {sorted(MATERIALS)}")
    W = max(4, int(math.ceil(size_uv_m[0] * tpm)))
    H = max(4, int(math.ceil(size_uv_m[1] * tpm)))
    img = MATERIALS[material](rng, W, H, float(tpm), float(detail), params)
    if img.shape != (H, W, 3) or img.dtype != np.uint8:
        raise AssertionError(f"material {material} returned {img.shape} {img.dtype}, expected {(H, W, 3)} uint8")
    return img


# ----------------------------------------------------------------------------------------------
# Atlas: all textures in one flat array, sampled bilinearly by (surface id, u, v in metres)
# ----------------------------------------------------------------------------------------------

SRGB_TO_LINEAR = ((np.arange(256, dtype=np.float32) / 255.0) ** 2.2).astype(np.float32)


class TextureAtlas:
    """Every surface's texture, flattened; ``sample`` returns linear albedo for (surface id, u, v)."""

    def __init__(self, textures: list[np.ndarray], sizes_uv_m: np.ndarray):
        if len(textures) != len(sizes_uv_m):
            raise ValueError(f"{len(textures)} textures for {len(sizes_uv_m)} surfaces")
        self.heights = np.array([t.shape[0] for t in textures], np.int64)
        self.widths = np.array([t.shape[1] for t in textures], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.heights * self.widths)[:-1]]).astype(np.int64)
        self.texels = np.concatenate([t.reshape(-1, 3) for t in textures], axis=0)
        sizes = np.asarray(sizes_uv_m, np.float64)
        self.size_v = sizes[:, 1]
        self.scale_u = self.widths / sizes[:, 0]  # texels per metre (exact fit of the texture to the surface)
        self.scale_v = self.heights / sizes[:, 1]

    @property
    def num_surfaces(self) -> int:
        return len(self.offsets)

    def sample(self, surface_ids: np.ndarray, uv_m: np.ndarray) -> np.ndarray:
        """Bilinear linear-albedo lookup: surface ids (P,), uv (P, 2) in metres -> (P, 3) float32 in [0, 1]."""
        s = np.asarray(surface_ids, np.int64)
        col = uv_m[:, 0] * self.scale_u[s] - 0.5
        row = (self.size_v[s] - uv_m[:, 1]) * self.scale_v[s] - 0.5
        c0, r0 = np.floor(col), np.floor(row)
        fc, fr = (col - c0).astype(np.float32)[:, None], (row - r0).astype(np.float32)[:, None]
        w_max, h_max = self.widths[s] - 1, self.heights[s] - 1
        c0i, r0i = c0.astype(np.int64), r0.astype(np.int64)
        c_a, c_b = np.clip(c0i, 0, w_max), np.clip(c0i + 1, 0, w_max)
        r_a, r_b = np.clip(r0i, 0, h_max), np.clip(r0i + 1, 0, h_max)
        base, width = self.offsets[s], self.widths[s]

        def texel(r, c):
            return SRGB_TO_LINEAR[self.texels[base + r * width + c]]

        top = texel(r_a, c_a) * (1 - fc) + texel(r_a, c_b) * fc
        bottom = texel(r_b, c_a) * (1 - fc) + texel(r_b, c_b) * fc
        return top * (1 - fr) + bottom * fr

    def mean_colours(self) -> np.ndarray:
        """Mean sRGB colour (S, 3) uint8 of every surface's texture (vertex colours of the exported mesh)."""
        out = np.empty((self.num_surfaces, 3), np.uint8)
        for i, (o, h, w) in enumerate(zip(self.offsets, self.heights, self.widths, strict=True)):
            out[i] = self.texels[o:o + h * w].mean(axis=0).round().astype(np.uint8)
        return out
