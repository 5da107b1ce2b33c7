"""Scene layouts: ``street`` and ``aerial``, deterministic given a seed.

World frame: metres, z up, ground ``z = 0`` (see `geometry`).

* ``street``: a straight road along world +x, 7 m of asphalt between 3 m sidewalks,
  building fronts at ``|y| = 6.5 m`` plus a per-building setback, from x = -45 to
  165 m, closed at both ends by a row of buildings across the road. Parked cars,
  street lights, trees and billboards. Trajectories drive along x in [0, 150].
* ``aerial``: a 7 x 7 grid of 40 m city blocks (10 m roads) centred on the origin,
  one to four buildings per block (some rotated), parks with trees, seen from a
  drone at ``layout["altitude"]`` metres.
"""

from __future__ import annotations

import numpy as np

from jaxrig.io.synthetic import textures as tx
from jaxrig.io.synthetic.atlas import build_atlas
from jaxrig.io.synthetic.geometry import Boxes, Cylinders, Scene, Sky

__all__ = ["SCENE_NAMES", "SceneBuilder", "build_scene"]

SCENE_NAMES = ("street", "aerial")


class SceneBuilder:
    """Collects materials and primitives, then freezes them into a `Scene`.

    Also the way to make small custom scenes (tests, experiments)::

        b = SceneBuilder()
        m = b.material(image, wrap=True)          # [H, W, 3] float in [0, 1], row 0 = top
        b.box(centre, half_size, [(m, (su, sv), (ou, ov))] * 3, yaw=0.0)
        scene = b.build("custom", 0, ground=(m, (su, sv), (ou, ov)), sky=sky, layout={})
    """

    def __init__(self):
        self.images, self.wraps = [], []
        self.boxes, self.cylinders = [], []

    def material(self, image: np.ndarray, wrap: bool) -> int:
        self.images.append(np.asarray(image, np.float32))
        self.wraps.append(bool(wrap))
        return len(self.images) - 1

    def box(self, centre, half, faces, yaw: float = 0.0) -> None:
        """``faces``: three ``(material, (su, sv), (ou, ov))`` for local x, y, z faces."""
        self.boxes.append((centre, half, yaw, faces))

    def cylinder(self, base, radius, height, side, cap) -> None:
        """``side``/``cap``: ``(material, (su, sv), (ou, ov))``."""
        self.cylinders.append((base, radius, height, side, cap))

    def build(self, name, seed, ground, sky, layout) -> Scene:
        # One never-hit dummy of each kind keeps every array non-empty.
        dummy_face = (0, (1.0, 1.0), (0.0, 0.0))
        boxes = self.boxes + [((0, 0, -1e6), (-1, -1, -1), 0.0, [dummy_face] * 3)]
        cyls = self.cylinders + [((0, 0, -1e6), 0.0, -1.0, dummy_face, dummy_face)]
        f32 = lambda x: np.asarray(x, np.float32)
        box_set = Boxes(
            centre=f32([b[0] for b in boxes]),
            half_size=f32([b[1] for b in boxes]),
            yaw=f32([b[2] for b in boxes]),
            material=np.asarray([[f[0] for f in b[3]] for b in boxes], np.int32),
            tex_scale=f32([[f[1] for f in b[3]] for b in boxes]),
            tex_offset=f32([[f[2] for f in b[3]] for b in boxes]),
        )
        cyl_set = Cylinders(
            base=f32([c[0] for c in cyls]),
            radius=f32([c[1] for c in cyls]),
            height=f32([c[2] for c in cyls]),
            material=np.asarray([[c[3][0], c[4][0]] for c in cyls], np.int32),
            tex_scale=f32([[c[3][1], c[4][1]] for c in cyls]),
            tex_offset=f32([[c[3][2], c[4][2]] for c in cyls]),
        )
        g_mat, g_scale, g_off = ground
        return Scene(
            name=name,
            seed=seed,
            boxes=box_set,
            cylinders=cyl_set,
            ground_material=int(g_mat),
            ground_tex_scale=f32(g_scale),
            ground_tex_offset=f32(g_off),
            atlas=build_atlas(self.images, self.wraps),
            sky=sky,
            layout=layout,
        )


def _fit(width_m: float, height_m: float):
    """Texture mapping that stretches one image exactly over a face."""
    return (1.0 / width_m, 1.0 / height_m), (0.0, 0.0)


def _tile(period_u: float, period_v: float, rng=None):
    """Repeating texture mapping with the given periods (m) and a random phase."""
    off = (0.0, 0.0) if rng is None else tuple(rng.random(2))
    return (1.0 / period_u, 1.0 / period_v), off


def _default_sky(rng) -> Sky:
    sun = np.array([0.45, -0.55, 0.7]) + rng.normal(0, 0.05, 3)
    return Sky(
        horizon=np.array([0.82, 0.86, 0.9], np.float32),
        zenith=np.array([0.32, 0.5, 0.8], np.float32),
        sun_direction=(sun / np.linalg.norm(sun)).astype(np.float32),
    )


def _generic_walls(b: SceneBuilder, rng, texel: float, n: int = 3) -> list[int]:
    """A few repeating 4 m x 4 m wall materials for the sides of buildings."""
    px = int(4.0 / texel)
    mats = []
    for i in range(n):
        if i % 2 == 0:
            col = np.array([0.6, 0.35, 0.25]) * rng.uniform(0.8, 1.2, 3)
            img = tx.bricks(rng, px, px, np.clip(col, 0, 0.9), (0.25 / texel, 0.075 / texel))
        else:
            img = tx.plaster(rng, px, px, rng.uniform(0.5, 0.8, 3))
        mats.append(b.material(img, wrap=True))
    return mats


def _street_ground(rng, x0: float, length: float, y_half: float, texel: float) -> np.ndarray:
    """Ground texture: rows are world y from -y_half up, columns world x from x0."""
    H, W = int(2 * y_half / texel), int(length / texel)
    ys = -y_half + (np.arange(H) + 0.5) * texel
    xs = x0 + (np.arange(W) + 0.5) * texel
    img = tx.asphalt(rng, H, W)
    ay = np.abs(ys)
    pav = tx.plaster(rng, H, W, np.array([0.62, 0.6, 0.56]))
    tile_lines = ((xs[None, :] % 0.5) < texel * 1.2) | ((ys[:, None] % 0.5) < texel * 1.2)
    pav = pav * np.where(tile_lines, 0.7, 1.0)[..., None]
    sidewalk = (ay > 3.7)[:, None]
    img = np.where(sidewalk[..., None], pav, img)
    curb = ((ay > 3.5) & (ay <= 3.7))[:, None]
    img = np.where(curb[..., None], np.float32(0.75), img)
    white = np.array([0.9, 0.9, 0.86], np.float32)
    edge = ((ay > 3.1) & (ay < 3.22))[:, None] * np.ones((1, W), bool)
    dash = ((ay < 0.07)[:, None]) & ((xs[None, :] % 9.0) < 3.0)
    marks = edge | dash
    for xc in rng.uniform(x0 + 30, x0 + length - 30, 2):  # zebra crossings
        stripes = (ay < 3.1) & ((ys % 1.0) < 0.5)
        marks |= stripes[:, None] & (np.abs(xs - xc) < 2.0)[None, :]
    wear = tx.fractal_noise(rng, H, W, 40, 3)[..., None]
    img = np.where(marks[..., None], white * (0.75 + 0.25 * wear), img)
    r = int(0.4 / texel)
    for xc in rng.uniform(x0 + 1, x0 + length - 1, int(length / 25)):  # manhole covers
        yc = rng.uniform(-2.5, 2.5)
        i0, j0 = int((yc + y_half) / texel) - r, int((xc - x0) / texel) - r
        win = img[i0 : i0 + 2 * r, j0 : j0 + 2 * r]
        wx, wy = xs[j0 : j0 + 2 * r], ys[i0 : i0 + 2 * r]
        d = np.hypot(wx[None, :] - xc, wy[:, None] - yc)
        win[d < 0.35] = 0.18
        win[(d < 0.3) & ((wx[None, :] * 10).astype(int) % 2 == 0)] = 0.28
    return np.clip(img, 0, 0.95).astype(np.float32)


def _car(b: SceneBuilder, rng, x: float, y: float, yaw: float) -> None:
    colour = np.clip(rng.uniform(0.1, 0.9, 3), 0, 0.9)
    length, width, height = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.7)
    side = b.material(tx.car_side(rng, 64, int(64 * length / height), colour), wrap=False)
    front_img = np.ones((48, 64, 3), np.float32) * colour
    front_img[4:20, 6:58] = 0.15
    front_img[30:38, 4:14] = front_img[30:38, 50:60] = 0.92
    front = b.material(front_img, wrap=False)
    top_img = np.ones((32, 64, 3), np.float32) * colour * 0.9
    top_img[4:28, 14:22] = top_img[4:28, 44:52] = 0.15
    top = b.material(top_img, wrap=False)
    faces = [(front, *_fit(width, height)), (side, *_fit(length, height)),
             (top, *_fit(length, width))]
    b.box((x, y, height / 2), (length / 2, width / 2, height / 2), faces, yaw)


def _street(seed: int) -> Scene:
    rng = np.random.default_rng([seed, 1])
    b = SceneBuilder()
    texel = 0.03
    x_start, x_end = -45.0, 165.0
    walls = _generic_walls(b, rng, texel)
    roofs = [b.material(tx.roof(rng, 128, 128), wrap=True) for _ in range(2)]
    for side in (1.0, -1.0):
        x = x_start
        while x < x_end - 4:
            w = min(rng.uniform(8, 16), x_end - x)
            h = rng.uniform(8, 24)
            setback, depth = rng.uniform(0.0, 1.2), rng.uniform(10, 18)
            front = b.material(tx.facade(rng, w, h, texel), wrap=False)
            faces = [(walls[rng.integers(len(walls))], *_tile(4.0, 4.0, rng)),
                     (front, *_fit(w, h)),
                     (roofs[rng.integers(len(roofs))], *_tile(8.0, 8.0, rng))]
            y_c = side * (6.5 + setback + depth / 2)
            b.box((x + w / 2, y_c, h / 2), (w / 2, depth / 2, h / 2), faces)
            x += w + (0.0 if rng.random() < 0.8 else rng.uniform(1.5, 3.0))
    for x_face, sgn in ((x_end + 7.0, 1.0), (x_start - 7.0, -1.0)):  # rows closing the road
        h = rng.uniform(14, 22)
        front = b.material(tx.facade(rng, 50.0, h, 0.04), wrap=False)
        faces = [(front, *_fit(50.0, h)), (walls[0], *_tile(4.0, 4.0, rng)),
                 (roofs[0], *_tile(8.0, 8.0, rng))]
        b.box((x_face + sgn * 8.0, 0.0, h / 2), (8.0, 25.0, h / 2), faces)
    # Parked cars, mostly on the right.
    for x in np.sort(rng.uniform(2.0, 150.0, 8)):
        y = -2.55 if rng.random() < 0.7 else 2.55
        _car(b, rng, float(x), y, float(rng.normal(0, 0.03)))
    metal = b.material(tx.plaster(rng, 64, 64, np.array([0.45, 0.47, 0.5])), wrap=True)
    metal_face = (metal, *_tile(1.0, 1.0, rng))
    for i, x in enumerate(np.arange(x_start + 10, x_end - 5, 22.0) + rng.uniform(-3, 3)):
        side = 1.0 if i % 2 == 0 else -1.0
        b.cylinder((x, side * 4.6, 0.0), 0.1, 6.6, metal_face, metal_face)
        b.box((x, side * 3.9, 6.6), (0.25, 0.8, 0.1), [metal_face] * 3)
    leaf = [b.material(tx.leaves(rng, 128, 128), wrap=True) for _ in range(2)]
    bark = b.material(tx.tinted(tx.fractal_noise(rng, 64, 64, 4), [0.35, 0.25, 0.18], 1.5), True)
    for x in rng.uniform(x_start + 5, x_end - 5, 7):
        side = 1.0 if rng.random() < 0.5 else -1.0
        r, h0, hc = rng.uniform(1.3, 2.0), rng.uniform(2.4, 3.0), rng.uniform(2.5, 4.0)
        b.cylinder((x, side * 5.1, 0.0), 0.18, h0 + 0.3, (bark, *_tile(0.6, 1.0, rng)),
                   (bark, *_tile(0.6, 1.0)))
        lm = leaf[rng.integers(2)]
        b.cylinder((x, side * 5.1, h0), r, hc, (lm, *_tile(3.0, 3.0, rng)),
                   (lm, *_tile(3.0, 3.0, rng)))
    for x in rng.uniform(20, 140, 2):  # billboards facing along the road
        side = 1.0 if rng.random() < 0.5 else -1.0
        name = tx.PHOTO_NAMES[rng.integers(len(tx.PHOTO_NAMES))]
        poster = b.material(tx.photo(name, 160, 240), wrap=False)
        for dy in (-1.2, 1.2):
            b.cylinder((x, side * 5.2 + dy, 0.0), 0.08, 3.0, metal_face, metal_face)
        b.box((x, side * 5.2, 4.1), (0.08, 1.65, 1.1), [(poster, *_fit(3.3, 2.2)), metal_face,
                                                         metal_face])
    # The ground texture spans the road and sidewalks (|y| < 8 m); it repeats beyond.
    ground_len, ground_half = x_end - x_start + 30.0, 8.0
    ground = b.material(_street_ground(rng, x_start - 15, ground_len, ground_half, 0.04), True)
    g_scale, _ = _fit(ground_len, 2 * ground_half)
    g_off = (-(x_start - 15) / ground_len, ground_half / (2 * ground_half))
    layout = {"x_range": [0.0, 150.0], "road_half_width": 3.5, "eye_height": 1.6}
    return b.build("street", seed, (ground, g_scale, g_off), _default_sky(rng), layout)


def _aerial_ground(rng, half, pitch, road, texel, centres, parks) -> np.ndarray:
    """Ground of the city grid: roads with markings, sidewalks, plazas and parks."""
    n = int(2 * half / texel)
    c = -half + (np.arange(n) + 0.5) * texel
    # Blocks are centred on multiples of `pitch`, roads half-way between them.
    local = lambda a: a % pitch - pitch / 2  # 0 on a road centre line
    lx, ly = np.abs(local(c))[None, :], np.abs(local(c))[:, None]
    img = tx.asphalt(rng, n, n, 0.3)
    plaza = tx.plaster(rng, n, n, np.array([0.62, 0.6, 0.55]))
    grid = ((c[None, :] % 1.0) < texel * 1.1) | ((c[:, None] % 1.0) < texel * 1.1)
    plaza *= np.where(grid, 0.8, 1.0)[..., None]
    inside = (lx > road / 2) & (ly > road / 2)
    img = np.where(inside[..., None], plaza, img)
    white = np.array([0.9, 0.9, 0.85], np.float32)
    centre_x = (lx < 0.08) & (ly > road / 2 + 1) & ((c[:, None] % 6.0) < 3.0)
    centre_y = (ly < 0.08) & (lx > road / 2 + 1) & ((c[None, :] % 6.0) < 3.0)
    img[centre_x | centre_y] = white
    # Block interiors: plaza (default), parking lot, gravel courtyard, or park.
    inner = pitch / 2 - road / 2 - 1.5
    park_set = {(round(x, 3), round(y, 3)) for x, y in parks}
    for bx in centres:
        for by in centres:
            i0, i1 = (int((by - inner + half) / texel), int((by + inner + half) / texel))
            j0, j1 = (int((bx - inner + half) / texel), int((bx + inner + half) / texel))
            if i0 < 0 or j0 < 0 or i1 > n or j1 > n:
                continue
            h, w = i1 - i0, j1 - j0
            kind = 3 if (round(bx, 3), round(by, 3)) in park_set else rng.integers(3)
            if kind == 1:  # parking: asphalt with stall lines every 2.5 m
                lot = tx.asphalt(rng, h, w, 0.38)
                stalls = (np.arange(w) * texel % 2.5) < 0.12
                rows = (np.abs(np.arange(h) * texel - inner) % (2 * inner / 3)) < 5.0
                lot[np.ix_(rows, stalls)] = white
                img[i0:i1, j0:j1] = lot
            elif kind == 2:  # gravel courtyard
                img[i0:i1, j0:j1] = tx.roof(rng, h, w)
            elif kind == 3:
                img[i0:i1, j0:j1] = tx.leaves(rng, h, w) * 1.2
    return np.clip(img, 0, 0.95).astype(np.float32)


def _aerial(seed: int) -> Scene:
    rng = np.random.default_rng([seed, 2])
    b = SceneBuilder()
    pitch, road, n_blocks = 40.0, 10.0, 7
    half = pitch * n_blocks / 2
    facades = [b.material(tx.facade(rng, 20.0, 36.0, 0.08, poster_prob=0.3), wrap=True)
               for _ in range(8)]
    roofs = [b.material(tx.roof(rng, 240, 240), wrap=False) for _ in range(10)]
    leaf = [b.material(tx.leaves(rng, 128, 128), wrap=True) for _ in range(2)]
    centres = -half + pitch / 2 + pitch * np.arange(n_blocks)
    parks = []
    for bx in centres:
        for by in centres:
            if rng.random() < 0.12:
                parks.append((bx, by))
                for _ in range(rng.integers(4, 9)):
                    tx_, ty_ = bx + rng.uniform(-11, 11), by + rng.uniform(-11, 11)
                    r = rng.uniform(2.0, 3.5)
                    lm = leaf[rng.integers(2)]
                    b.cylinder((tx_, ty_, 2.0), r, rng.uniform(4, 7), (lm, *_tile(3, 3, rng)),
                               (lm, *_tile(4, 4, rng)))
                continue
            usable = pitch - road - 4.0  # 26 m of building land per block side
            split = rng.integers(1, 3, size=2)  # 1 or 2 lots along x and along y
            lot = usable / split
            for ix in range(split[0]):
                for iy in range(split[1]):
                    cx = bx - usable / 2 + lot[0] * (ix + 0.5)
                    cy = by - usable / 2 + lot[1] * (iy + 0.5)
                    hx = lot[0] / 2 - rng.uniform(0.5, 2.0)
                    hy = lot[1] / 2 - rng.uniform(0.5, 2.0)
                    yaw = 0.0
                    if rng.random() < 0.15:
                        yaw = rng.uniform(-0.35, 0.35)
                        hx, hy = hx * 0.75, hy * 0.75
                    h = float(np.clip(rng.lognormal(np.log(15), 0.5), 5, 60))
                    fac = facades[rng.integers(len(facades))]
                    # Facades repeat every 20 m; v offset 0 puts street level at the bottom.
                    faces = [(fac, (1 / 20.0, 1 / 36.0), (rng.random(), 0.0)),
                             (fac, (1 / 20.0, 1 / 36.0), (rng.random(), 0.0)),
                             (roofs[rng.integers(len(roofs))], *_fit(2 * hx, 2 * hy))]
                    b.box((cx, cy, h / 2), (hx, hy, h / 2), faces, yaw)
                    if rng.random() < 0.3:  # stair housing / machine room on the roof
                        sx, sy = rng.uniform(1.5, 3.0, 2)
                        fc = (fac, *_tile(20.0, 36.0, rng))
                        b.box((cx, cy, h + 1.5), (sx, sy, 1.5),
                              [fc, fc, (roofs[0], *_fit(2 * sx, 2 * sy))], yaw)
    g_half = half + 20.0
    texel = 0.125
    ground = b.material(_aerial_ground(rng, g_half, pitch, road, texel, centres, parks), wrap=True)
    g_scale, _ = _fit(2 * g_half, 2 * g_half)
    layout = {"half_extent": half, "altitude": 55.0, "block_pitch": pitch}
    return b.build("aerial", seed, (ground, g_scale, (0.5, 0.5)), _default_sky(rng), layout)


def build_scene(name: str, seed: int = 0) -> Scene:
    """Build the synthetic scene ``name`` (one of `SCENE_NAMES`), deterministic in ``seed``.

    Different seeds vary the layout (building widths, heights, setbacks, objects) and
    all textures.
    """
    builders = {"street": _street, "aerial": _aerial}
    if name not in builders:
        raise ValueError(f"unknown scene {name!r}; valid scenes: {', '.join(SCENE_NAMES)}")
    return builders[name](int(seed))
