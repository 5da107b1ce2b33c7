"""Procedural and photographic textures for the synthetic scenes (host side, NumPy).

Every generator returns an albedo image ``[H, W, 3]`` float32 in ``[0, 1]`` whose
row 0 is the *top* of the surface (as seen from outside, upright). Generators take a
``numpy.random.Generator`` so a scene is deterministic given its seed. Sizes are in
texels; the scene builder decides the metres-per-texel of each surface.

Photographs come from ``skimage.data`` (bundled with scikit-image, no download).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

__all__ = [
    "PHOTO_NAMES",
    "asphalt",
    "bricks",
    "car_side",
    "facade",
    "fractal_noise",
    "leaves",
    "photo",
    "plaster",
    "roof",
    "tinted",
]

# Colour photographs, then grey ones used as material detail.
PHOTO_NAMES = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "hubble_deep_field",
    "stereo_motorcycle",
    "immunohistochemistry",
    "colorwheel",
)
_GREY_NAMES = ("brick", "grass", "gravel", "moon", "camera", "text", "page", "clock", "coins")


@functools.cache
def _load(name: str) -> np.ndarray:
    import skimage.data

    img = getattr(skimage.data, name)()
    if isinstance(img, tuple):  # stereo_motorcycle returns (left, right, disparity)
        img = img[0]
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    img = img[..., :3].astype(np.float32) / 255.0
    img.setflags(write=False)
    return img


def photo(name: str, height: int, width: int) -> np.ndarray:
    """The ``skimage.data`` photograph ``name`` centre-cropped to the aspect and resized.

    Returns ``[height, width, 3]`` float32 in ``[0, 1]``.
    """
    img = _load(name)
    h, w = img.shape[:2]
    aspect = width / height
    if w / h > aspect:
        cw, ch = int(round(h * aspect)), h
    else:
        cw, ch = w, int(round(w / aspect))
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    crop = img[y0 : y0 + ch, x0 : x0 + cw]
    interp = cv2.INTER_AREA if cw > width else cv2.INTER_CUBIC
    return np.clip(cv2.resize(crop, (width, height), interpolation=interp), 0, 1)


def _grey(name: str, height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """A random crop of a grey ``skimage.data`` image, tiled/resized to ``[h, w]``."""
    img = _load(name)[..., 0]
    h, w = img.shape
    scale = rng.uniform(0.6, 1.0)
    ch, cw = max(8, int(h * scale)), max(8, int(w * scale))
    y0, x0 = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    crop = img[y0 : y0 + ch, x0 : x0 + cw]
    reps = (int(np.ceil(height / ch)), int(np.ceil(width / cw)))
    return np.tile(crop, reps)[:height, :width]


def fractal_noise(
    rng: np.random.Generator, height: int, width: int, cell: float, octaves: int = 4
) -> np.ndarray:
    """Band-limited fractal value noise ``[height, width]`` float32, roughly in ``[0, 1]``.

    ``cell`` is the coarsest feature size in texels; each octave halves it and
    halves the amplitude.
    """
    out = np.zeros((height, width), np.float32)
    amp, total = 1.0, 0.0
    for _ in range(octaves):
        gh, gw = max(2, int(height / cell) + 2), max(2, int(width / cell) + 2)
        grid = rng.random((gh, gw), dtype=np.float32)
        up = cv2.resize(grid, (int((gw - 1) * cell) + 1, int((gh - 1) * cell) + 1),
                        interpolation=cv2.INTER_CUBIC)
        out += amp * up[:height, :width]
        total += amp
        amp *= 0.5
        cell = max(1.0, cell / 2)
    return np.clip(out / total, 0, 1)


def tinted(grey: np.ndarray, colour, contrast: float = 1.0) -> np.ndarray:
    """``[H, W]`` grey detail in [0, 1] times an RGB colour: ``[H, W, 3]``."""
    g = 1.0 + contrast * (grey - grey.mean())
    return np.clip(g[..., None] * np.asarray(colour, np.float32), 0, 1).astype(np.float32)


def plaster(rng: np.random.Generator, height: int, width: int, colour) -> np.ndarray:
    """Painted plaster: a colour with stains at several scales."""
    n = 0.6 * fractal_noise(rng, height, width, 64, 5) + 0.4 * rng.random((height, width))
    return tinted(n.astype(np.float32), colour, 0.35)


def bricks(
    rng: np.random.Generator, height: int, width: int, colour, brick_texels=(8.0, 2.6)
) -> np.ndarray:
    """Running-bond brick wall with per-brick colour variation and mortar joints.

    ``brick_texels`` is one brick's (width, height) in texels including the joint.
    """
    bw, bh = brick_texels
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    row = np.floor(yy / bh)
    xs = xx + (row % 2) * bw * 0.5
    col = np.floor(xs / bw)
    fx, fy = xs / bw - col, yy / bh - row
    mortar = (fx < 0.12) | (fy < 0.2)
    ids = (row * 7919 + col * 104729).astype(np.int64) % 65536
    lut = rng.uniform(0.75, 1.15, size=65536).astype(np.float32)
    base = np.asarray(colour, np.float32) * lut[ids][..., None]
    grain = 1.0 + 0.15 * (rng.random((height, width), dtype=np.float32) - 0.5)
    img = base * grain[..., None]
    img[mortar] = np.float32(0.72) * np.array([0.85, 0.83, 0.8], np.float32)
    dirt = 0.8 + 0.2 * fractal_noise(rng, height, width, 48, 3)
    return np.clip(img * dirt[..., None], 0, 1).astype(np.float32)


def _window(rng: np.random.Generator, h: int, w: int, frame_colour) -> np.ndarray:
    """One window ``[h, w, 3]``: frame, mullions, glass with sky reflection or curtains."""
    img = np.empty((h, w, 3), np.float32)
    img[:] = frame_colour
    f = max(1, int(round(min(h, w) * 0.08)))
    gh, gw = h - 2 * f, w - 2 * f
    if gh < 2 or gw < 2:
        return img
    yy = np.linspace(0, 1, gh, dtype=np.float32)[:, None]
    if rng.random() < 0.35:  # curtains
        c = rng.uniform(0.3, 0.9, 3).astype(np.float32)
        folds = 0.8 + 0.2 * np.sin(np.linspace(0, rng.uniform(8, 20), gw))[None, :]
        glass = c * folds[..., None] * np.ones((gh, 1, 1), np.float32)
    else:
        top = np.array([0.55, 0.65, 0.75], np.float32) * rng.uniform(0.7, 1.1)
        bottom = np.array([0.12, 0.15, 0.2], np.float32)
        glass = (top * (1 - yy[..., None]) + bottom * yy[..., None]) * np.ones((1, gw, 1))
        streak = fractal_noise(rng, gh, gw, max(2.0, gw / 3), 2)
        glass = glass * (0.8 + 0.4 * streak[..., None])
    img[f : f + gh, f : f + gw] = glass
    m = max(1, f // 2)
    img[f : f + gh, w // 2 - m : w // 2 + m] = frame_colour  # vertical mullion
    if rng.random() < 0.5:
        y = f + int(gh * 0.35)
        img[y - m : y + m, f : f + gw] = frame_colour
    return img


def _frame(img: np.ndarray, border: int, value: float) -> None:
    """Paint a ``border``-texel frame of ``value`` around ``img`` in place."""
    img[:border], img[-border:], img[:, :border], img[:, -border:] = value, value, value, value


def _paste(dst: np.ndarray, src: np.ndarray, y: int, x: int) -> None:
    h, w = src.shape[:2]
    H, W = dst.shape[:2]
    y0, x0, y1, x1 = max(y, 0), max(x, 0), min(y + h, H), min(x + w, W)
    if y1 > y0 and x1 > x0:
        dst[y0:y1, x0:x1] = src[y0 - y : y1 - y, x0 - x : x1 - x]


def facade(
    rng: np.random.Generator,
    width_m: float,
    height_m: float,
    texel_m: float,
    with_shop: bool = True,
    poster_prob: float = 0.5,
) -> np.ndarray:
    """A building front: wall material, floors of windows, shop front, poster, cornice.

    Returns ``[round(height_m / texel_m), round(width_m / texel_m), 3]``; row 0 is the
    roof line, the last row is street level.
    """
    H, W = max(8, int(round(height_m / texel_m))), max(8, int(round(width_m / texel_m)))
    px = 1.0 / texel_m  # texels per metre
    style = rng.choice(["brick", "plaster", "panels", "brickphoto"])
    hue = rng.uniform(0.45, 0.85, 3).astype(np.float32)
    if style == "brick":
        col = np.array([0.62, 0.32, 0.22], np.float32) * rng.uniform(0.8, 1.2, 3)
        wall = bricks(rng, H, W, np.clip(col, 0, 0.9), (0.25 * px, 0.075 * px))
    elif style == "brickphoto":
        wall = tinted(_grey("brick", H, W, rng), hue * np.array([1.0, 0.8, 0.7]), 1.2)
    elif style == "panels":
        wall = plaster(rng, H, W, hue * 0.9)
        step = int(rng.uniform(1.2, 2.0) * px)
        wall[::step] *= 0.6
        wall[:, ::step] *= 0.6
    else:
        wall = plaster(rng, H, W, hue)
    img = wall.copy()
    frame = np.array([0.9, 0.9, 0.88], np.float32) * rng.uniform(0.3, 1.0)
    ground_h = rng.uniform(3.8, 4.6)
    floor_h = rng.uniform(2.9, 3.5)
    win_w, win_h = rng.uniform(0.9, 1.6), rng.uniform(1.3, 1.9)
    spacing = rng.uniform(win_w + 0.8, win_w + 2.0)
    n_cols = max(1, int((width_m - 0.6) // spacing))
    margin = (width_m - n_cols * spacing) / 2 + (spacing - win_w) / 2
    z = ground_h if with_shop else 0.8
    while z + win_h + 0.9 < height_m - 0.6:
        for c in range(n_cols):
            if rng.random() < 0.05:
                continue
            wy = int((height_m - (z + 0.9 + win_h)) * px)
            wx = int((margin + c * spacing) * px)
            _paste(img, _window(rng, int(win_h * px), int(win_w * px), frame), wy, wx)
        band = int((height_m - z) * px)
        img[max(0, band - 2) : band + 1] *= 0.75
        z += floor_h
    # Cornice at the roof line.
    img[: max(2, int(0.35 * px))] = frame * 0.8 + 0.1 * rng.random((1, 1, 3))
    if with_shop:
        base = H - int(ground_h * px)
        sign_h = int(0.6 * px)
        sign = tinted(_grey("text", sign_h, W, rng), rng.uniform(0.2, 0.9, 3), 1.5)
        img[base : base + sign_h] = sign
        shop_y = base + sign_h + int(0.2 * px)
        shop_h = H - shop_y - int(0.4 * px)
        door_w = int(1.1 * px)
        shop_w = max(8, W - door_w - int(1.5 * px))
        name = PHOTO_NAMES[rng.integers(len(PHOTO_NAMES))]
        display = photo(name, shop_h, shop_w) * 0.75 + 0.05
        display[:, :: max(4, int(1.2 * px))] = frame
        _paste(img, display, shop_y, int(0.5 * px))
        door = np.full((H - shop_y, door_w, 3), 0.25, np.float32) * rng.uniform(0.5, 1.5, 3)
        _paste(img, np.clip(door, 0, 1), shop_y, W - door_w - int(0.5 * px))
    if rng.random() < poster_prob and height_m > 9:
        ph, pw = int(rng.uniform(2.0, 3.0) * px), int(rng.uniform(3.0, 4.5) * px)
        pw = min(pw, W - 4)
        name = PHOTO_NAMES[rng.integers(len(PHOTO_NAMES))]
        poster = photo(name, ph, pw)
        border = max(1, int(0.1 * px))
        _frame(poster, border, 0.1)
        _paste(img, poster, int(rng.uniform(0.2, 0.45) * H), int((W - pw) * rng.random()))
    streaks = 0.88 + 0.12 * fractal_noise(rng, H, W, 32, 3)
    return np.clip(img * streaks[..., None], 0, 0.95).astype(np.float32)


def asphalt(rng: np.random.Generator, height: int, width: int, lightness: float = 0.32):
    """Asphalt: gravel-photo grain, fine noise, large patches of repair."""
    grain = _grey("gravel", height, width, rng)
    fine = rng.random((height, width), dtype=np.float32)
    patches = fractal_noise(rng, height, width, 96, 3)
    g = 0.5 * grain + 0.2 * fine + 0.3 * patches
    return tinted(g.astype(np.float32), np.full(3, lightness) * np.array([1.0, 1.0, 1.04]), 0.8)


def roof(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A flat roof seen from above: gravel, tar or tiles, with vents and panels."""
    kind = rng.integers(3)
    if kind == 0:
        img = tinted(_grey("gravel", height, width, rng), rng.uniform(0.45, 0.7) * np.ones(3), 1.0)
    elif kind == 1:
        img = plaster(rng, height, width, np.full(3, rng.uniform(0.2, 0.35)))
    else:
        col = np.array([0.6, 0.3, 0.2], np.float32) * rng.uniform(0.8, 1.2)
        img = bricks(rng, height, width, col, (6.0, 6.0))
    for _ in range(rng.integers(2, 7)):  # vents and solar panels
        h, w = rng.integers(4, max(5, height // 5)), rng.integers(4, max(5, width // 4))
        y, x = rng.integers(0, max(1, height - h)), rng.integers(0, max(1, width - w))
        if rng.random() < 0.5:
            panel = np.full((h, w, 3), [0.1, 0.14, 0.3], np.float32)
            panel[::3] = 0.6
            panel[:, ::3] = 0.6
        else:
            panel = np.full((h, w, 3), rng.uniform(0.5, 0.85), np.float32)
            panel[-max(1, h // 4) :] *= 0.5
        _paste(img, panel, y, x)
    _frame(img, max(1, min(height, width) // 30), 0.7)
    return np.clip(img, 0, 0.95).astype(np.float32)


def car_side(rng: np.random.Generator, height: int, width: int, colour) -> np.ndarray:
    """Side of a car box: body colour, a window band, two wheels, a door seam."""
    img = np.ones((height, width, 3), np.float32) * np.asarray(colour, np.float32)
    img *= (0.9 + 0.1 * fractal_noise(rng, height, width, 8, 2))[..., None]
    top = int(0.08 * height)
    win = slice(top, int(0.42 * height))
    img[win, int(0.15 * width) : int(0.85 * width)] = [0.15, 0.18, 0.22]
    img[win, int(0.49 * width) : int(0.51 * width)] = np.asarray(colour) * 0.7
    img[: top] = np.asarray(colour) * 0.8
    img[int(0.45 * height) : int(0.85 * height), int(0.5 * width)] *= 0.5
    yy, xx = np.mgrid[0:height, 0:width]
    r = 0.22 * height
    for cx in (0.2 * width, 0.8 * width):
        d = np.hypot(xx - cx, yy - (height - r))
        img[d < r] = 0.08
        img[d < 0.5 * r] = 0.55
    return np.clip(img, 0, 0.95)


def leaves(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Tree foliage: the grass photo tinted green with dark clumps."""
    g = 0.6 * _grey("grass", height, width, rng) + 0.4 * fractal_noise(rng, height, width, 16)
    col = np.array([0.25, 0.45, 0.18], np.float32) * rng.uniform(0.8, 1.2)
    return tinted(g.astype(np.float32), col, 1.2)
