"""A texture atlas with mip pyramids, packed for gather-based lookup in JAX.

All materials' mip levels live in one ``[T, 4]`` ``uint32`` array: row ``i`` holds
the 2 x 2 texel quad ``(x, y), (x + 1, y), (x, y + 1), (x + 1, y + 1)`` whose top-left
texel is ``i`` (RGB packed as ``r | g << 8 | b << 16``; neighbours past an edge wrap
or clamp as the material says), so one gather fetches a whole bilinear footprint.
Material ``m`` at level ``l`` is a ``height x width`` row-major block starting at
row ``level_offset[m, l]``.
Level 0 is the full image; level l + 1 halves each side (rounded up) with an
area filter, down to 1 texel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["TextureAtlas", "build_atlas", "pack_rgb", "unpack_rgb"]


@dataclass(frozen=True)
class TextureAtlas:
    """Packed textures. ``M`` materials, ``L`` = the largest level count.

    Attributes:
      texels: ``[T, 4]`` uint32, packed 8-bit RGB 2 x 2 quads of every level of every
        material.
      level_offset: ``[M, L]`` int32, start of each level in ``texels`` (levels past a
        material's last repeat its last level).
      level_size: ``[M, L, 2]`` int32, ``(width, height)`` of each level.
      num_levels: ``[M]`` int32.
      wrap: ``[M]`` bool, True: the texture repeats; False: clamp to the edge (a
        texture that covers exactly one face).
    """

    texels: np.ndarray
    level_offset: np.ndarray
    level_size: np.ndarray
    num_levels: np.ndarray
    wrap: np.ndarray

    @property
    def num_materials(self) -> int:
        return int(self.num_levels.shape[0])

    def base_size(self, material: int) -> tuple[int, int]:
        """``(width, height)`` of level 0 of ``material``."""
        w, h = self.level_size[material, 0]
        return int(w), int(h)


def pack_rgb(img: np.ndarray) -> np.ndarray:
    """``[..., 3]`` float in [0, 1] to ``[...]`` uint32 ``r | g << 8 | b << 16`` (8-bit)."""
    q = np.clip(np.rint(np.asarray(img, np.float32) * 255.0), 0, 255).astype(np.uint32)
    return q[..., 0] | (q[..., 1] << 8) | (q[..., 2] << 16)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Inverse of `pack_rgb`: ``[...]`` uint32 to ``[..., 3]`` float32 in [0, 1]."""
    p = np.asarray(packed, np.uint32)
    chans = [(p >> s) & 255 for s in (0, 8, 16)]
    return np.stack(chans, -1).astype(np.float32) / 255.0


def _mip_chain(img: np.ndarray) -> list[np.ndarray]:
    levels = [np.asarray(img, np.float32)]
    while max(levels[-1].shape[:2]) > 1:
        h, w = levels[-1].shape[:2]
        nh, nw = max(1, (h + 1) // 2), max(1, (w + 1) // 2)
        levels.append(cv2.resize(levels[-1], (nw, nh), interpolation=cv2.INTER_AREA))
    return levels


def _quads(packed: np.ndarray, wrap: bool) -> np.ndarray:
    """``[H, W]`` packed texels to ``[H * W, 4]`` 2 x 2 quads (right, down, diagonal)."""
    h, w = packed.shape
    xs, ys = np.arange(w) + 1, np.arange(h) + 1
    xs = xs % w if wrap else np.minimum(xs, w - 1)
    ys = ys % h if wrap else np.minimum(ys, h - 1)
    right = packed[:, xs]
    quad = np.stack([packed, right, packed[ys], right[ys]], -1)
    return quad.reshape(h * w, 4)


def build_atlas(images: list[np.ndarray], wrap: list[bool]) -> TextureAtlas:
    """Pack albedo images ``[H_m, W_m, 3]`` float32 (row 0 = top) into a `TextureAtlas`."""
    if len(images) != len(wrap):
        raise ValueError(f"{len(images)} images but {len(wrap)} wrap flags")
    chains = [_mip_chain(im) for im in images]
    n_lev = max(len(c) for c in chains)
    offsets = np.zeros((len(images), n_lev), np.int64)
    sizes = np.zeros((len(images), n_lev, 2), np.int32)
    blocks, cursor = [], 0
    for m, chain in enumerate(chains):
        for lev in range(n_lev):
            level = chain[min(lev, len(chain) - 1)]
            h, w = level.shape[:2]
            sizes[m, lev] = (w, h)
            if lev < len(chain):
                offsets[m, lev] = cursor
                blocks.append(_quads(pack_rgb(level), wrap[m]))
                cursor += h * w
            else:
                offsets[m, lev] = offsets[m, len(chain) - 1]
    if cursor >= 2**31:
        raise ValueError(f"texture atlas too large: {cursor} texels")
    return TextureAtlas(
        texels=np.concatenate(blocks),
        level_offset=offsets.astype(np.int32),
        level_size=sizes,
        num_levels=np.array([len(c) for c in chains], np.int32),
        wrap=np.asarray(wrap, bool),
    )
