"""Procedural texture tiles and the material families that share them across classes.

A texture is a periodic grayscale tile in [0, 1]; a material mixes two colours by that value.
Materials are drawn from *families* (wood, paint, fabric, ...) and each class draws from several
families, with families shared between classes on purpose: a wooden table looks like a wooden
floor, a sofa like a bed, a painting like a window, so a single view is sometimes ambiguous.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

TILE = 256  # texels per tile side (tiles are periodic, so lookups wrap)

# Pattern ids (index into ``texture_tiles()``).
PLASTER, FINE, WOOD, TILES, STRIPES, WEAVE, BLOBS, SKY, SCREEN = range(9)


def _periodic_noise(rng, beta: float, fmin: float = 1.0, fmax: float = TILE / 2,
                    aniso=(1.0, 1.0)) -> np.ndarray:
    """Periodic 1/f^beta noise by filtering white noise in the Fourier domain, scaled to [0, 1]."""
    white = rng.standard_normal((TILE, TILE))
    fy = np.fft.fftfreq(TILE)[:, None] * TILE * aniso[1]
    fx = np.fft.rfftfreq(TILE)[None, :] * TILE * aniso[0]
    f = np.sqrt(fx ** 2 + fy ** 2)
    filt = np.where((f >= fmin) & (f <= fmax), 1.0 / np.maximum(f, 1e-9) ** beta, 0.0)
    n = np.fft.irfft2(np.fft.rfft2(white) * filt, s=(TILE, TILE))
    lo, hi = np.percentile(n, [1, 99])
    return np.clip((n - lo) / (hi - lo), 0, 1)


@lru_cache(maxsize=1)
def texture_tiles() -> np.ndarray:
    """The fixed library of pattern tiles, (num_patterns, TILE, TILE) float32, deterministic."""
    rng = np.random.default_rng(20190616)
    x = (np.arange(TILE) / TILE)[None, :].repeat(TILE, 0)
    y = x.T
    tiles = []
    # plaster: pink noise with fine detail (walls, ceilings, painted furniture)
    tiles.append(0.6 * _periodic_noise(rng, 1.0) + 0.4 * _periodic_noise(rng, 0.5, fmin=16))
    # fine grain (plastic, paper, carpet)
    tiles.append(_periodic_noise(rng, 0.3, fmin=8))
    # wood: rings distorted by low-frequency noise plus streaks along the grain
    warp = _periodic_noise(rng, 1.5, fmax=8)
    streak = _periodic_noise(rng, 0.8, aniso=(1.0, 8.0))
    tiles.append(0.55 * (0.5 + 0.5 * np.sin(2 * np.pi * (6 * x + 1.5 * warp))) + 0.45 * streak)
    # tiles with grout lines and per-tile brightness
    n = 4
    cell = (np.floor(x * n) + n * np.floor(y * n)).astype(int)
    bright = rng.uniform(0.35, 0.85, n * n)[cell]
    grout = np.minimum(np.abs(x * n - np.round(x * n)), np.abs(y * n - np.round(y * n))) < 0.04
    tiles.append(np.where(grout, 0.05, bright + 0.15 * _periodic_noise(rng, 0.5, fmin=8) - 0.07))
    # stripes (wallpaper, book covers)
    tiles.append(0.7 * (0.5 + 0.5 * np.tanh(4 * np.sin(2 * np.pi * 8 * x))) +
                 0.3 * _periodic_noise(rng, 0.7))
    # weave (fabric)
    tiles.append(0.25 * (2 + np.sin(2 * np.pi * 48 * x) + np.sin(2 * np.pi * 48 * y)) * 0.6 +
                 0.4 * _periodic_noise(rng, 1.0))
    # blobs (prints, paintings, patterned fabric)
    tiles.append(1 / (1 + np.exp(-12 * (_periodic_noise(rng, 2.0, fmax=12) - 0.5))) * 0.85 +
                 0.15 * _periodic_noise(rng, 0.3, fmin=8))
    # sky-like: smooth bright with soft clouds (windows, some paintings)
    tiles.append(0.7 * _periodic_noise(rng, 2.5, fmax=10) + 0.3 * _periodic_noise(rng, 0.8, fmin=8))
    # screen: dark with faint reflections (tv, dark objects)
    tiles.append(0.5 * _periodic_noise(rng, 2.0, fmax=16) +
                 0.5 * _periodic_noise(rng, 0.2, fmin=32))
    return np.clip(np.stack(tiles), 0, 1).astype(np.float32)


MIP_LEVELS = 8  # 256, 128, ..., 2 texels


@lru_cache(maxsize=1)
def texture_mips():
    """Mip pyramid of the tiles by 2x2 averaging: (flat float32 array, offsets, sizes) per level.

    Level l of pattern p, texel (x, y), is ``flat[offsets[l] + (p * sizes[l] + y) * sizes[l] + x]``.
    """
    level = texture_tiles()
    flats, offsets, sizes, off = [], [], [], 0
    for _ in range(MIP_LEVELS):
        n = level.shape[1]
        flats.append(level.reshape(-1))
        offsets.append(off)
        sizes.append(n)
        off += level.size
        level = level.reshape(len(level), n // 2, 2, n // 2, 2).mean(axis=(2, 4))
    return np.concatenate(flats), np.array(offsets, np.int64), np.array(sizes, np.int64)


@dataclass(frozen=True)
class Family:
    patterns: tuple        # pattern ids to choose from
    palette: tuple         # base RGB colours in [0, 1]
    contrast: tuple        # (min, max) of 1 - |colour_b / colour_a| darkening
    scale: tuple           # (min, max) metres per tile
    emissive: float = 0.0  # self-lit fraction (windows)
    second_colour: bool = False  # colour_b drawn from the palette instead of a darker shade


FAMILIES = {
    "wood": Family((WOOD,), ((0.55, 0.36, 0.2), (0.7, 0.5, 0.3), (0.35, 0.22, 0.12),
                             (0.8, 0.65, 0.45), (0.45, 0.3, 0.22)), (0.3, 0.55), (0.6, 1.6)),
    "paint": Family((PLASTER, STRIPES, FINE), ((0.9, 0.88, 0.82), (0.82, 0.85, 0.88),
                                               (0.85, 0.78, 0.65), (0.7, 0.8, 0.72),
                                               (0.88, 0.75, 0.7), (0.6, 0.65, 0.75)),
                    (0.15, 0.35), (0.8, 2.5)),
    "fabric": Family((WEAVE, FINE, BLOBS), ((0.6, 0.2, 0.2), (0.25, 0.35, 0.6), (0.5, 0.5, 0.45),
                                            (0.3, 0.5, 0.35), (0.75, 0.7, 0.6), (0.35, 0.3, 0.4),
                                            (0.85, 0.85, 0.8)), (0.25, 0.5), (0.4, 1.0)),
    "plastic": Family((FINE, PLASTER), ((0.1, 0.1, 0.1), (0.8, 0.8, 0.8), (0.8, 0.2, 0.15),
                                        (0.2, 0.4, 0.8), (0.9, 0.75, 0.2), (0.3, 0.6, 0.3)),
                      (0.15, 0.35), (0.2, 0.6)),
    "print": Family((BLOBS, STRIPES, TILES), ((0.8, 0.2, 0.2), (0.2, 0.3, 0.7), (0.9, 0.8, 0.3),
                                              (0.2, 0.6, 0.4), (0.95, 0.95, 0.9), (0.15, 0.15, 0.2),
                                              (0.7, 0.4, 0.7)), (0.2, 0.5), (0.15, 0.8),
                    second_colour=True),
    "tile": Family((TILES,), ((0.85, 0.85, 0.8), (0.6, 0.55, 0.5), (0.4, 0.45, 0.5),
                              (0.75, 0.65, 0.55)), (0.3, 0.6), (0.8, 1.6)),
    "sky": Family((SKY, PLASTER), ((0.75, 0.85, 0.95), (0.9, 0.92, 0.95), (0.6, 0.75, 0.9)),
                  (0.2, 0.4), (0.8, 2.0), emissive=0.6),
    "dark": Family((SCREEN, FINE), ((0.08, 0.08, 0.1), (0.15, 0.15, 0.18), (0.1, 0.12, 0.15)),
                   (0.1, 0.5), (0.5, 1.5)),
}

# Which families each class draws from (weights), overlapping on purpose.
CLASS_FAMILIES = {
    "bed": {"fabric": 0.7, "print": 0.2, "wood": 0.1},
    "books": {"print": 0.5, "plastic": 0.3, "fabric": 0.1, "dark": 0.1},
    "ceiling": {"paint": 0.9, "tile": 0.1},
    "chair": {"wood": 0.5, "fabric": 0.25, "plastic": 0.25},
    "floor": {"wood": 0.5, "tile": 0.25, "fabric": 0.25},
    "furniture": {"wood": 0.55, "paint": 0.3, "plastic": 0.15},
    "objects": {"plastic": 0.4, "print": 0.2, "fabric": 0.15, "wood": 0.1, "dark": 0.1,
                "paint": 0.05},
    "painting": {"print": 0.6, "sky": 0.25, "dark": 0.15},
    "sofa": {"fabric": 0.8, "print": 0.1, "dark": 0.1},
    "table": {"wood": 0.7, "paint": 0.15, "plastic": 0.15},
    "tv": {"dark": 0.85, "plastic": 0.15},
    "wall": {"paint": 0.8, "tile": 0.1, "print": 0.1},
    "window": {"sky": 0.8, "paint": 0.2},
}


class MaterialTable:
    """Growing table of materials; ``arrays()`` gives the per-material arrays the renderer uses."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows = []

    def add(self, family: str) -> int:
        fam = FAMILIES[family]
        r = self.rng
        base = np.asarray(fam.palette[r.integers(len(fam.palette))])
        col_a = np.clip(base * r.uniform(0.85, 1.15, 3), 0.02, 1)
        if fam.second_colour:
            col_b = np.asarray(fam.palette[r.integers(len(fam.palette))]) * r.uniform(0.8, 1.1)
        else:
            col_b = col_a * (1 - r.uniform(*fam.contrast))
        self.rows.append((int(fam.patterns[r.integers(len(fam.patterns))]), col_a,
                          np.clip(col_b, 0.01, 1), r.uniform(*fam.scale), r.uniform(0, 1, 2),
                          fam.emissive))
        return len(self.rows) - 1

    def for_class(self, class_name: str) -> int:
        """A new material for an object of ``class_name``, from that class's families."""
        fams = CLASS_FAMILIES[class_name]
        names = list(fams)
        p = np.array([fams[n] for n in names])
        return self.add(names[self.rng.choice(len(names), p=p / p.sum())])

    def arrays(self) -> dict:
        pat, a, b, s, off, em = zip(*self.rows)
        return dict(pattern=np.array(pat, np.int64), colour_a=np.array(a, np.float32),
                    colour_b=np.array(b, np.float32), scale=np.array(s, np.float64),
                    offset=np.array(off, np.float64), emissive=np.array(em, np.float32))
