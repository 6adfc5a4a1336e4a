"""Procedural appearance of the inspected site, synthesised once per scene into 2-D texture maps.

Nothing here runs per pixel per frame: every material is painted once into a uint8 sRGB texture (an
"atlas" over a part's surface parameterisation, or a small tiled detail map), and `Texture.sample`
reads it per frame with `cv2.remap` (bilinear) at a mip level chosen from the pixel footprint.

Looks ("presets"):
- "white" (default, honest): flat white paint with the little texture real towers and blades have —
  sub-percent paint noise, weld seams, flange joints with bolt rows, faint dirt streaks, a splash zone and
  a door at the base. This is the surface on which the paper's SfM failed above the base.
- "textured": the same plus strong multi-scale noise and coloured markings, for SfM experiments.
The foundation (concrete), the ground (grass, gravel) and the horizon are textured in both looks.

Units: texture coordinates are texels with texel centres at integers (the `cv2.remap` convention);
`texel_m` says how many metres a level-0 texel spans. Colours are sRGB in [0, 1] when float.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from aerial_common.logcontract import TextureBand

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

PRESETS = ("white", "textured")

# Where the white look's base features end, above the foundation's top: the splash zone's darkening (25 %,
# e-folding 0.35 m) falls under the paint noise 1 m up; the access door with its frame reaches 2.5 m.
SPLASH_TOP_ABOVE_BASE_M = 1.0
DOOR_TOP_ABOVE_BASE_M = 2.5


def texture_bands(preset: str, base_z_m: float) -> tuple[TextureBand, ...]:
    """Texture classes of the painted surface by height, bottom up, for the log's structure truth: in the
    white look, "textured" up to the splash zone's top, "mixed" up to the door's, "white" above; in the
    textured look, "textured" everywhere. (The foundation's concrete is textured in both.)"""
    if preset == "textured":
        return (TextureBand("textured", None),)
    return (
        TextureBand("textured", base_z_m + SPLASH_TOP_ABOVE_BASE_M),
        TextureBand("mixed", base_z_m + DOOR_TOP_ABOVE_BASE_M),
        TextureBand("white", None),
    )


@dataclass(frozen=True)
class Look:
    """Texture strength of the painted parts (tower, blades, nacelle, hub) for one preset."""

    paint_noise: float  # relative albedo std of the multi-scale paint noise
    paint_fine_noise: float  # relative std of texel-scale noise (orange peel, grime)
    dirt: float  # strength of rain/dirt streaks (relative darkening)
    markings_per_m2: float  # coloured markings (textured preset only)
    marking_contrast: float


LOOKS: dict[str, Look] = {
    "white": Look(
        paint_noise=0.010, paint_fine_noise=0.006, dirt=0.035, markings_per_m2=0.0, marking_contrast=0
    ),
    "textured": Look(
        paint_noise=0.16, paint_fine_noise=0.08, dirt=0.06, markings_per_m2=1.2, marking_contrast=0.55
    ),
}

PAINT_WHITE = np.array([0.91, 0.915, 0.905], dtype=np.float32)  # sRGB, slightly warm white (RAL 9010-ish)
CONCRETE = np.array([0.60, 0.59, 0.56], dtype=np.float32)
GRASS = np.array([0.30, 0.42, 0.17], dtype=np.float32)
GRAVEL = np.array([0.60, 0.57, 0.52], dtype=np.float32)
DIRT_TINT = np.array([0.80, 0.72, 0.60], dtype=np.float32)  # multiplicative colour of grime


# --------------------------------------------------------------------------------------------------
# Noise fields (built once per scene, vectorised with cv2.resize)
# --------------------------------------------------------------------------------------------------


def value_noise(
    shape: tuple[int, int], cell_px: tuple[float, float], rng: np.random.Generator, wrap_x: bool = False
) -> F32:
    """Smooth, isotropic zero-mean random field of unit std with features of about `cell_px` = (rows,
    cols) texels: Gaussian-filtered white noise (no lattice artefacts, unlike interpolated value noise).

    It is synthesised at a reduced resolution (a cell spans ≥ 4 texels there) and upsampled bicubically;
    with `wrap_x` it is periodic in x (θ around a tower, tiled maps)."""
    h, w = shape
    fr = _reduction(cell_px[0], h)
    fc = _reduction(cell_px[1], w)
    sh, sw = h // fr, w // fc
    sig_r = max(0.4 * cell_px[0] / fr, 0.3)
    sig_c = max(0.4 * cell_px[1] / fc, 0.3)
    pr, pc = int(math.ceil(3 * sig_r)) + 1, int(math.ceil(3 * sig_c)) + 1
    white = rng.standard_normal((sh, sw), dtype=np.float32)
    padded = np.pad(white, ((0, 0), (pc, pc)), mode="wrap" if wrap_x else "reflect")
    padded = np.pad(padded, ((pr, pr), (0, 0)), mode="reflect")
    field = cv2.GaussianBlur(padded, (0, 0), sigmaX=sig_c, sigmaY=sig_r, borderType=cv2.BORDER_REFLECT)
    field = field[pr : pr + sh, pc : pc + sw]
    std = float(field.std()) or 1.0
    field = field * np.float32(1.0 / std)
    if fr == 1 and fc == 1:
        return field
    return upsample(field, (fr, fc), wrap_x)


def _reduction(cell: float, size: int) -> int:
    """Largest power-of-two factor dividing `size` that keeps a cell ≥ 4 texels."""
    f = 1
    while cell / (2 * f) >= 4 and size % (2 * f) == 0:
        f *= 2
    return f


def white_noise(shape: tuple[int, int], rng: np.random.Generator) -> F32:
    """Texel-scale zero-mean noise of unit std (uniform: cheaper to draw than Gaussian)."""
    out = rng.random(shape, dtype=np.float32)
    out -= np.float32(0.5)
    out *= np.float32(math.sqrt(12.0))
    return out


def fractal_noise(
    shape: tuple[int, int],
    cell_px: tuple[float, float],
    octaves: int,
    rng: np.random.Generator,
    wrap_x: bool = False,
    persistence: float = 0.6,
) -> F32:
    """Sum of `octaves` noise fields, each half the feature size and `persistence` the amplitude of the
    last; normalised to unit std. Summed at the coarsest resolution that resolves the finest octave,
    then upsampled once: the cost is about one full-size resize."""
    scale_last = 0.5 ** (octaves - 1)
    fr = _reduction(cell_px[0] * scale_last, shape[0])
    fc = _reduction(cell_px[1] * scale_last, shape[1])
    small = (shape[0] // fr, shape[1] // fc)
    acc = np.zeros(small, dtype=np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        cells = (max(1.0, cell_px[0] * 0.5**k / fr), max(1.0, cell_px[1] * 0.5**k / fc))
        cv2.scaleAdd(value_noise(small, cells, rng, wrap_x), amp, acc, dst=acc)
        total += amp**2
        amp *= persistence
    acc *= np.float32(1.0 / math.sqrt(total))
    return upsample(acc, (fr, fc), wrap_x) if fr * fc > 1 else acc


def upsample(img: F32, factor: tuple[int, int], wrap_x: bool) -> F32:
    """Bicubic upsampling by integer (row, column) factors; periodic in x if `wrap_x` (no seam)."""
    fr, fc = factor
    pad = 2
    src = np.pad(img, ((0, 0), (pad, pad)), mode="wrap" if wrap_x else "edge")
    src = np.pad(src, ((pad, pad), (0, 0)), mode="edge")
    up = cv2.resize(src, (src.shape[1] * fc, src.shape[0] * fr), interpolation=cv2.INTER_CUBIC)
    h, w = img.shape[0] * fr, img.shape[1] * fc
    return up[pad * fr : pad * fr + h, pad * fc : pad * fc + w]  # a view: no copy


def to_u8(lum: F32, colour: NDArray[np.float32], tint: F32 | None = None, tint_rgb=None) -> U8:
    """sRGB uint8 image = colour × lum, optionally × lerp(1, tint_rgb, tint) per texel (grime)."""
    lt = cv2.multiply(lum, tint) if tint is not None else None
    chans = []
    for c in range(3):
        a = float(colour[c]) * 255.0
        if lt is None:
            chans.append(cv2.convertScaleAbs(lum, alpha=a))
        else:
            # a·lum·(1 − tint·(1 − rgb_c)) in one saturating pass straight to uint8.
            chans.append(cv2.addWeighted(lum, a, lt, -a * (1.0 - float(tint_rgb[c])), 0.0, dtype=cv2.CV_8U))
    return cv2.merge(chans)


def draw_markings(
    img: U8, count: int, contrast: float, rng: np.random.Generator, size_px: tuple[float, float]
) -> None:
    """Coloured blobs, bars and rings drawn in place (textured preset): strong, non-repetitive features."""
    h, w = img.shape[:2]
    for _ in range(count):
        colour = (rng.random(3) * 255).astype(int)
        base = img[min(h - 1, int(rng.integers(h))), min(w - 1, int(rng.integers(w)))].astype(float)
        col = tuple(int(v) for v in (1 - contrast) * base + contrast * colour)
        cx, cy = int(rng.integers(w)), int(rng.integers(h))
        sx = max(2, int(size_px[1] * rng.uniform(0.3, 1.5)))
        sy = max(2, int(size_px[0] * rng.uniform(0.3, 1.5)))
        kind = rng.integers(3)
        if kind == 0:
            cv2.ellipse(img, (cx, cy), (sx, sy), 0, 0, 360, col, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (cx - sx, cy - sy // 3), (cx + sx, cy + sy // 3), col, -1, cv2.LINE_AA)
        else:
            cv2.ellipse(img, (cx, cy), (sx, sy), 0, 0, 360, col, max(1, sx // 4), cv2.LINE_AA)


# --------------------------------------------------------------------------------------------------
# Textures with mip levels
# --------------------------------------------------------------------------------------------------


class Texture:
    """An sRGB uint8 texture with a box-filtered mip pyramid, sampled bilinearly with `cv2.remap`.

    `wrap` repeats the texture in both axes (tiled detail maps); `wrap_x` only in x (θ around a tower).
    """

    def __init__(
        self, image: U8, texel_m: float, wrap_x: bool = False, wrap: bool = False, min_size: int = 4
    ) -> None:
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError("texture must be an HxWx3 uint8 image")
        self.texel_m = float(texel_m)
        self.wrap = wrap
        self.wrap_x = wrap_x or wrap
        self.levels: list[U8] = [np.ascontiguousarray(image)]
        while min(self.levels[-1].shape[:2]) >= 2 * min_size:
            prev = self.levels[-1]
            self.levels.append(
                cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
            )

    @property
    def shape(self) -> tuple[int, int]:
        return self.levels[0].shape[:2]

    @property
    def nbytes(self) -> int:
        return sum(level.nbytes for level in self.levels)

    def sample(self, x_px: F32, y_px: F32, footprint_texels: F32 | None = None) -> U8:
        """Bilinear samples (N, 3) uint8 at level-0 texel coordinates; the mip level per point is
        floor(log2(footprint)) (sharp rather than blurry; mild aliasing where the level changes)."""
        n = x_px.shape[0]
        border = cv2.BORDER_WRAP if self.wrap_x else cv2.BORDER_REPLICATE
        if n == 0:
            return np.empty((0, 3), dtype=np.uint8)
        if footprint_texels is None or len(self.levels) == 1:
            return _remap_points(self.levels[0], x_px, y_px, border, self.wrap)
        # floor(log2(f)) from the float's exponent (frexp returns f = m·2^e with m in [0.5, 1)).
        level = np.frexp(np.maximum(footprint_texels, np.float32(1.0)))[1] - 1
        np.minimum(level, len(self.levels) - 1, out=level)
        counts = np.bincount(level, minlength=len(self.levels))
        present = np.flatnonzero(counts)
        if len(present) == 1:
            lv = int(present[0])
            return self._sample_level(lv, x_px, y_px, border)
        out = np.empty((n, 3), dtype=np.uint8)
        for lv in present:
            idx = np.flatnonzero(level == lv)
            out[idx] = self._sample_level(int(lv), x_px[idx], y_px[idx], border)
        return out

    def _sample_level(self, lv: int, x: F32, y: F32, border: int) -> U8:
        if lv == 0:
            return _remap_points(self.levels[0], x, y, border, self.wrap)
        s = np.float32(0.5**lv)
        off = np.float32(0.5 * s - 0.5)  # texel centres: x_L = (x + 0.5)·2^-L − 0.5
        return _remap_points(self.levels[lv], x * s + off, y * s + off, border, self.wrap)


_REMAP_COLS = 1024  # cv2.remap needs maps under SHRT_MAX per side: fold point lists into rows of 1024


def _remap_points(img: U8, x: F32, y: F32, border: int, wrap_both: bool) -> U8:
    n = x.shape[0]
    rows = -(-n // _REMAP_COLS)
    mx = np.zeros(rows * _REMAP_COLS, dtype=np.float32)
    my = np.zeros(rows * _REMAP_COLS, dtype=np.float32)
    if wrap_both:
        # Tiled maps are addressed far outside [0, W): fold first (float32 keeps sub-texel precision).
        h, w = img.shape[:2]
        np.mod(x, np.float32(w), out=mx[:n])
        np.mod(y, np.float32(h), out=my[:n])
    else:
        mx[:n] = x
        my[:n] = y
    res = cv2.remap(
        img, mx.reshape(rows, _REMAP_COLS), my.reshape(rows, _REMAP_COLS), cv2.INTER_LINEAR, borderMode=border
    )
    return res.reshape(-1, 3)[:n]


# --------------------------------------------------------------------------------------------------
# Material painters (once per scene)
# --------------------------------------------------------------------------------------------------


def paint_tower(
    shape: tuple[int, int],
    height_m: float,
    mean_circumference_m: float,
    base_circumference_m: float,
    base_z_m: float,
    look: Look,
    rng: np.random.Generator,
    door_theta_rad: float = -math.pi / 2,
) -> U8:
    """Tower atlas over (θ, z): columns θ ∈ [0, 2π) (wrapping), rows from the top (row 0, z = height)
    to the bottom. `base_z_m` is where the tower leaves the foundation (splash zone, door at θ =
    `door_theta_rad` from +x)."""
    h, w = shape
    tz = height_m / h  # metres per row
    tu = mean_circumference_m / w  # metres per column at mean radius (noise cells in metres)

    def cells(m_rows: float, m_cols: float) -> tuple[float, float]:
        return (m_rows / tz, m_cols / tu)

    lum = np.ones(shape, dtype=np.float32)
    cv2.scaleAdd(fractal_noise(shape, cells(4.0, 4.0), 4, rng, wrap_x=True), look.paint_noise, lum, dst=lum)
    cv2.scaleAdd(white_noise(shape, rng), look.paint_fine_noise, lum, dst=lum)
    z_rows = height_m - (np.arange(h, dtype=np.float32) + 0.5) * tz  # z of each row

    # Rain streaks: vertically elongated noise, stronger near the top (runoff from the nacelle) and at the
    # base; a splash zone of soil just above the foundation.
    streak = fractal_noise(shape, cells(3.0, 0.12), 1, rng, wrap_x=True)
    streak_profile = (
        0.35 + 0.65 * np.exp(-(height_m - z_rows) / 6.0) + 0.5 * np.exp(-(z_rows - base_z_m) / 2.0)
    )
    dirt = np.clip(streak, 0.0, None) * (look.dirt * streak_profile)[:, None].astype(np.float32)
    splash = np.exp(-np.clip(z_rows - base_z_m, 0.0, None) / 0.35).astype(np.float32)
    splash_noise = np.clip(0.6 + 0.5 * fractal_noise(shape, cells(0.08, 0.08), 1, rng, wrap_x=True), 0.0, 1.5)
    dirt += splash[:, None] * splash_noise * np.float32(0.25)
    np.clip(dirt, 0.0, 0.8, out=dirt)

    # Welded cans (~2.8 m) with a staggered longitudinal seam each; flange joints at the section breaks.
    def row_of(z: float) -> int:
        return int(round((height_m - z) / tz))

    for z in np.arange(base_z_m + 2.8, height_m - 0.5, 2.8):
        r = row_of(float(z))
        if 1 <= r < h - 1:
            lum[r] -= 0.025
            lum[r - 1] += 0.012  # highlight of the raised bead
    can_edges = [base_z_m, *np.arange(base_z_m + 2.8, height_m, 2.8), height_m]
    for k in range(len(can_edges) - 1):
        c = int((0.37 * k % 1.0) * w)
        r0, r1 = row_of(can_edges[k + 1]), row_of(can_edges[k])
        lum[max(r0, 0) : min(r1, h), c] -= 0.02
    bolt_pitch_cols = max(2, int(0.18 / tu))
    bolt_r = max(1, int(round(0.015 / tz)))
    for z in (0.33 * height_m, 0.66 * height_m):
        r = row_of(z)
        lum[max(r - 1, 0) : r + 2] -= 0.06
        for c in range(bolt_pitch_cols // 2, w, bolt_pitch_cols):
            cv2.circle(lum, (c, r + 3 * bolt_r), bolt_r, 0.86, -1, cv2.LINE_AA)

    img = to_u8(lum, PAINT_WHITE, dirt, DIRT_TINT)
    _draw_door(img, height_m, base_z_m, tz, door_theta_rad, base_circumference_m)
    if look.markings_per_m2 > 0:
        area = mean_circumference_m * height_m
        draw_markings(
            img, int(look.markings_per_m2 * area), look.marking_contrast, rng, (0.25 / tz, 0.25 / tu)
        )
    return img


def _draw_door(
    img: U8, height_m: float, base_z_m: float, tz: float, theta: float, base_circ_m: float
) -> None:
    """Access door with frame, hinges, handle, a vent grille and a sign (sizes in metres): part of the
    feature-rich base."""
    w = img.shape[1]
    tu = base_circ_m / w  # metres per column at the base

    def col(x_m: float) -> int:  # door-centred horizontal offset → column
        return int(round((theta % (2 * math.pi)) / (2 * math.pi) * w + x_m / tu))

    def row(z_m: float) -> int:  # height above the foundation → row
        return int(round((height_m - base_z_m - z_m) / tz))

    def px(m: float) -> int:
        return max(1, int(round(m / min(tu, tz))))

    hw = 0.45
    cv2.rectangle(img, (col(-hw - 0.04), row(2.44)), (col(hw + 0.04), row(0.26)), (150, 150, 148), -1)
    cv2.rectangle(img, (col(-hw), row(2.4)), (col(hw), row(0.3)), (200, 202, 200), -1)
    cv2.rectangle(img, (col(-hw), row(2.4)), (col(hw), row(0.3)), (60, 60, 60), px(0.012), cv2.LINE_AA)
    for zh in (0.8, 2.0):  # hinges
        cv2.rectangle(
            img, (col(-hw - 0.03), row(zh + 0.06)), (col(-hw + 0.03), row(zh - 0.06)), (90, 90, 90), -1
        )
    cv2.rectangle(img, (col(hw - 0.12), row(1.37)), (col(hw - 0.03), row(1.33)), (40, 40, 40), -1)  # handle
    for k in range(6):  # vent grille
        r = row(0.5 + 0.04 * k)
        cv2.line(img, (col(-0.22), r), (col(0.22), r), (110, 110, 110), px(0.012), cv2.LINE_AA)
    cv2.rectangle(img, (col(-0.15), row(2.2)), (col(0.15), row(2.1)), (30, 70, 160), -1)  # sign
    cv2.putText(
        img,
        "T-01",
        (col(-0.13), row(2.115)),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.06 / (22 * tz),
        (240, 240, 240),
        px(0.008),
    )
    for z in np.arange(0.3, 2.4, 0.15):  # bolts around the door frame
        for x in (-hw - 0.07, hw + 0.07):
            cv2.circle(img, (col(x), row(float(z))), px(0.012), (120, 120, 118), -1, cv2.LINE_AA)


def paint_concrete(shape: tuple[int, int], texel_m: float, rng: np.random.Generator, wrap_x: bool) -> U8:
    """Foundation concrete: multi-scale mottling, aggregate speckles, formwork lines, stains."""
    cell = 1.0 / texel_m
    lum = np.ones(shape, dtype=np.float32)
    cv2.scaleAdd(fractal_noise(shape, (0.8 * cell, 0.8 * cell), 5, rng, wrap_x), 0.09, lum, dst=lum)
    cv2.scaleAdd(white_noise(shape, rng), 0.05, lum, dst=lum)
    speck = rng.random(shape, dtype=np.float32)
    lum[speck > 0.985] *= 0.7
    lum[speck < 0.01] *= 1.15
    stains = np.clip(value_noise(shape, (0.4 * cell, 0.4 * cell), rng, wrap_x) - 1.0, 0.0, None)
    lum *= 1.0 - 0.25 * np.clip(stains, 0.0, 1.0)
    h, w = shape
    for r in range(int(0.3 * cell), h, int(0.3 * cell) or 1):
        lum[r] *= 0.92
    for c in range(0, w, max(1, int(1.2 * cell))):
        lum[:, c] *= 0.9
    return to_u8(lum, CONCRETE)


def paint_blade(
    shape: tuple[int, int],
    span_m: float,
    mean_perimeter_m: float,
    look: Look,
    rng: np.random.Generator,
    label: str,
) -> U8:
    """Blade atlas over (around-section arc length u, span s): columns wrap around the section with the
    trailing edge at u = 0 and the leading edge at u = 0.5; rows run root (row 0) → tip."""
    h, w = shape
    ts = span_m / h
    tu = mean_perimeter_m / w
    lum = np.ones(shape, dtype=np.float32)
    cv2.scaleAdd(
        fractal_noise(shape, (3.0 / ts, 1.5 / tu), 4, rng, wrap_x=True), look.paint_noise, lum, dst=lum
    )
    cv2.scaleAdd(white_noise(shape, rng), look.paint_fine_noise, lum, dst=lum)
    # Bond lines at the leading and trailing edges; a leading-edge protection tape a shade greyer.
    lum[:, 0] -= 0.05
    lum[:, w - 1] -= 0.05
    lum[:, w // 2] -= 0.03
    lep = int(0.05 / tu) + 1
    lum[h // 3 :, w // 2 - lep : w // 2 + lep] -= 0.02
    # Bug and dirt speckles on the outer leading edge.
    speck = rng.random((h - h // 2, 2 * lep), dtype=np.float32)
    lum[h // 2 :, w // 2 - lep : w // 2 + lep] -= np.where(speck > 0.97, 0.08, 0.0).astype(np.float32)
    img = to_u8(lum, PAINT_WHITE)
    # Lightning receptors near the tip on both faces, and a root label.
    r_rec = int(0.96 * h)
    for c in (w // 4, 3 * w // 4):
        cv2.circle(img, (c, r_rec), max(2, int(0.03 / tu)), (70, 70, 72), -1, cv2.LINE_AA)
    r_lab = int(1.2 / ts)
    scale = max(0.3, 0.08 / ts / 22.0)
    cv2.putText(
        img,
        label,
        (w // 4 - int(0.2 / tu), r_lab),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (40, 40, 40),
        2,
        cv2.LINE_AA,
    )
    if look.markings_per_m2 > 0:
        draw_markings(
            img,
            int(look.markings_per_m2 * span_m * mean_perimeter_m),
            look.marking_contrast,
            rng,
            (0.2 / ts, 0.2 / tu),
        )
    return img


def paint_panel_tile(size: int, texel_m: float, look: Look, rng: np.random.Generator) -> U8:
    """Tiled detail for nacelle, hub and posts (multiplied by a per-face tint): GRP panels, grey-ish."""
    cell = 1.0 / texel_m
    lum = np.ones((size, size), dtype=np.float32)
    cv2.scaleAdd(
        fractal_noise((size, size), (0.5 * cell, 0.5 * cell), 4, rng, True),
        max(look.paint_noise, 0.012),
        lum,
        dst=lum,
    )
    cv2.scaleAdd(white_noise((size, size), rng), look.paint_fine_noise, lum, dst=lum)
    step = size // 2
    for k in range(0, size, step):
        lum[k] -= 0.05
        lum[:, k] -= 0.05
    out = to_u8(lum, np.ones(3, dtype=np.float32))
    if look.markings_per_m2 > 0:
        draw_markings(
            out,
            int(look.markings_per_m2 * (size * texel_m) ** 2),
            look.marking_contrast,
            rng,
            (0.2 * cell, 0.2 * cell),
        )
    return out


def paint_grass(size: int, texel_m: float, rng: np.random.Generator) -> U8:
    """Tiled grass: blades of lighter/darker green, soil specks, a few flowers. Only fine detail
    (≤ ~0.3 m): larger variation lives in the non-tiled site maps, so the tile's repeat stays invisible."""
    cell = 1.0 / texel_m
    shape = (size, size)
    lum = 1.0 + 0.16 * fractal_noise(shape, (0.15 * cell, 0.15 * cell), 3, rng, True)
    lum += 0.12 * white_noise(shape, rng)
    hue = fractal_noise(shape, (0.3 * cell, 0.3 * cell), 2, rng, True)
    soil = np.clip(fractal_noise(shape, (0.06 * cell, 0.06 * cell), 2, rng, True) - 1.8, 0.0, 1.0)
    soil_rgb = np.array([0.42, 0.34, 0.24], dtype=np.float32)
    chans = []
    for c in range(3):
        g = lum * (GRASS[c] * (1.0 + 0.12 * hue * (1.0 if c == 0 else -0.3)))
        chans.append(cv2.convertScaleAbs(g * (1.0 - soil) + soil_rgb[c] * soil, alpha=255.0))
    out = cv2.merge(chans)
    n = int(size * size * 0.01)
    xs, ys = rng.integers(0, size, n), rng.integers(0, size, n)
    ang = rng.uniform(0.0, math.pi, n)  # seen from above, blades lie every way (no world-fixed stripes)
    ln = rng.uniform(0.02, 0.06, n) * cell
    x1 = (xs + ln * np.cos(ang)).astype(int).tolist()
    y1 = (ys - ln * np.sin(ang)).astype(int).tolist()
    cols = np.clip(GRASS[None, :] * rng.uniform(0.6, 1.4, n)[:, None] * 255, 0, 255).astype(int).tolist()
    for x, y, xe, ye, col in zip(xs.tolist(), ys.tolist(), x1, y1, cols):
        cv2.line(out, (x, y), (xe, ye), col, 1)
    for _ in range(int(size * size * 2e-5)):
        col = (230, 220, 70) if rng.random() < 0.6 else (235, 235, 235)
        cv2.circle(
            out, (int(rng.integers(size)), int(rng.integers(size))), max(1, int(0.006 * cell)), col, -1
        )
    return out


def paint_gravel(size: int, texel_m: float, rng: np.random.Generator) -> U8:
    """Tiled crushed-stone gravel: pebbles of 1.5–4 cm in varied greys over finer grit."""
    cell = 1.0 / texel_m
    shape = (size, size)
    lum = 0.8 + 0.1 * fractal_noise(shape, (0.1 * cell, 0.1 * cell), 3, rng, True)
    lum += 0.12 * white_noise(shape, rng)
    out = to_u8(lum, GRAVEL)
    n = int((size * texel_m) ** 2 / 0.03**2)
    xs, ys = rng.integers(0, size, n), rng.integers(0, size, n)
    rad = np.maximum(1, np.round(rng.uniform(0.0075, 0.02, n) * cell)).astype(int)
    cols = np.clip(GRAVEL[None, :] * rng.uniform(0.6, 1.25, n)[:, None] * 255, 0, 255).astype(int).tolist()
    for x, y, r, col in zip(xs.tolist(), ys.tolist(), rad.tolist(), cols):
        cv2.circle(out, (x, y), r, col, -1)
    # Contact shadows between pebbles: darken where the pebble layer has edges.
    edges = cv2.Laplacian(cv2.cvtColor(out, cv2.COLOR_RGB2GRAY), cv2.CV_16S, ksize=3)
    shade = np.clip(1.0 - np.abs(edges).astype(np.float32) / 600.0, 0.7, 1.0)
    return cv2.convertScaleAbs(out.astype(np.float32) * shade[..., None])


def paint_ground_variation(
    size: int, extent_m: float, pad_radius_m: float | None, rng: np.random.Generator, feature_m: float
) -> U8:
    """Low-frequency ground map centred on the tower axis (not tiled): R = brightness × 128,
    G = gravel weight × 255, B = hue shift × 128 + 128. With `pad_radius_m`, gravel covers a pad around the
    tower and an access track along −x that fades into the grass within the map."""
    texel = extent_m / size
    shape = (size, size)
    octaves = max(1, min(6, int(math.log2(max(feature_m / texel / 4.0, 1.0))) + 1))
    bright = 1.0 + 0.14 * fractal_noise(shape, (feature_m / texel, feature_m / texel), octaves, rng)
    hue = fractal_noise(shape, (0.6 * feature_m / texel, 0.6 * feature_m / texel), max(1, octaves - 2), rng)
    out = np.empty((size, size, 3), dtype=np.uint8)
    out[..., 0] = cv2.convertScaleAbs(bright, alpha=128.0)
    out[..., 2] = cv2.convertScaleAbs(1.0 + 0.5 * hue, alpha=128.0)
    if pad_radius_m is None:
        out[..., 1] = 0
        return out
    c = (np.arange(size, dtype=np.float32) + 0.5) * np.float32(texel) - np.float32(extent_m / 2)
    gx, gy = np.meshgrid(c, c)  # offsets from the tower axis; rows are +y
    edge = 0.6 * fractal_noise(shape, (1.5 / texel, 1.5 / texel), 3, rng)
    r = np.hypot(gx, gy)
    pad = np.clip((pad_radius_m - r + edge) / 0.3, 0.0, 1.0)
    reach = 0.4 * extent_m
    track = np.clip((1.8 - np.abs(gy + 0.5 * edge)) / 0.3, 0.0, 1.0) * np.clip((-gx) / 2.0, 0.0, 1.0)
    track *= np.clip((reach + gx) / (0.2 * reach), 0.0, 1.0)  # fades out before the map's edge
    out[..., 1] = cv2.convertScaleAbs(np.maximum(pad, track), alpha=255.0)
    # Fade to neutral (brightness 1, no gravel, no hue) towards the edge: samples beyond the map
    # replicate its border, which must not smear into stripes.
    ramp = np.clip((0.5 * extent_m - np.maximum(np.abs(gx), np.abs(gy))) / (0.1 * extent_m), 0.0, 1.0)
    for ch in (0, 2):
        out[..., ch] = cv2.convertScaleAbs(128.0 + (out[..., ch].astype(np.float32) - 128.0) * ramp)
    return out


# Sky / far background: an equirectangular map in (azimuth, elevation) over [EL_MIN, EL_MAX].
SKY_EL_MIN_DEG = -20.0
SKY_EL_MAX_DEG = 90.0


def paint_sky(shape: tuple[int, int], rng: np.random.Generator) -> U8:
    """Radiance map of everything far: sky gradient with soft clouds, a jagged tree line around the
    horizon and hazy far fields below it. Columns are azimuth [−π, π) (wrapping), rows elevation from
    SKY_EL_MAX (row 0) down to SKY_EL_MIN."""
    h, w = shape
    el = np.deg2rad(SKY_EL_MAX_DEG - (np.arange(h) + 0.5) * (SKY_EL_MAX_DEG - SKY_EL_MIN_DEG) / h).astype(
        np.float32
    )
    zenith = np.array([0.32, 0.52, 0.85], dtype=np.float32)
    horizon = np.array([0.74, 0.82, 0.92], dtype=np.float32)
    tree_rgb = np.array([0.14, 0.22, 0.11], dtype=np.float32)
    far_rgb = np.array([0.33, 0.43, 0.22], dtype=np.float32)
    haze = np.array([0.60, 0.67, 0.68], dtype=np.float32)
    t = np.clip(np.sin(np.clip(el, 0.0, None)), 0.0, 1.0) ** 0.6
    clouds = np.clip(fractal_noise(shape, (h / 6.0, w / 24.0), 5, rng, True) - 0.3, 0.0, 1.5) / 1.5
    cloud_w = clouds * (0.7 * np.clip(el / 0.1, 0.0, 1.0))[:, None]
    # Tree line: top elevation varies with azimuth (a 1-D multi-scale profile); textured foliage.
    prof = fractal_noise((4, w), (1.0, w / 40.0), 5, rng, True)[0]
    # Trees ~15 m tall at the ground's edge (~1 km) seen from 2 m: tops at ~0.8° elevation.
    top_el = np.deg2rad(0.8 + 0.3 * prof).astype(np.float32)
    foliage = 1.0 + 0.25 * fractal_noise(shape, (4.0, 4.0), 3, rng, True)
    trees = (el[:, None] < top_el[None, :]) & (el[:, None] > np.float32(np.deg2rad(-0.3)))
    below = np.broadcast_to(el[:, None] <= np.float32(np.deg2rad(-0.3)), shape)
    # Haze fades into the far fields within a couple of degrees below the horizon.
    depth = np.clip(-el / np.float32(np.deg2rad(2.5)), 0.0, 1.0)[:, None]
    out = np.empty((h, w, 3), dtype=np.uint8)
    for c in range(3):
        sky = (horizon[c] * (1 - t) + zenith[c] * t)[:, None] * np.ones((1, w), dtype=np.float32)
        sky += (np.float32(0.95) - sky) * cloud_w
        far = (far_rgb[c] * depth + haze[c] * (1 - depth)) * (0.92 + 0.08 * foliage)
        ch = np.where(trees, tree_rgb[c] * foliage, np.where(below, far, sky))
        out[..., c] = cv2.convertScaleAbs(ch.astype(np.float32), alpha=255.0)
    return out
