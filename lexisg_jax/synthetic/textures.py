"""Procedural and photographic textures, and the texture atlas the renderer samples.

Every face of the world carries a :class:`Material`: a texture of the catalogue
(:data:`CATALOGUE`, by name), a per-face colour *tint* (the room's palette), the
texel density on the surface (texels per metre) and a mapping:

* ``"planar"``: texture coordinates follow the face (horizontal faces: the part's
  local x / y; vertical faces: along the face and down), so a wall, a floor or a
  cabinet side is covered at a fixed physical scale with a random offset per part;
* ``"fit"``: one rectangle of the face shows the whole texture once (pictures,
  posters, windows, rugs).

Catalogue textures are square ``size x size`` sRGB images (uint8), generated from
fixed seeds (the same name and size give the same image bit for bit, cached per
process): multi-octave spectral noise for plaster, stains and mottling; wood planks
with grain and seams; tiles with grout; carpet, fabric weaves and plaids; painted
wood panels; brushed metal; book spines; rugs; procedural posters; windows with an
outdoor view; leaves; and photographs that ship with scikit-image (read from the
installed package, no network). Rooms draw their own textures and tints, and some
decor repeats across rooms, so place recognition meets real aliasing.

The :class:`TextureAtlas` of a world packs the textures it uses with their mip
levels into one flat array; :meth:`TextureAtlas.sample` looks up the texel of each
point at the mip level of its pixel footprint (no aliasing shimmer between frames).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

__all__ = [
    "CATALOGUE",
    "DOOR_FRAME_MATERIAL",
    "Material",
    "TextureAtlas",
    "catalogue_names",
    "texture_image",
]

#: Mip levels kept per texture (level l is ``size >> l`` texels wide).
MIP_LEVELS = 5
#: Default texture size (texels); ``quality="fast"`` worlds use half of it.
TEXTURE_SIZE = 512


@dataclass(frozen=True)
class Material:
    """A catalogue texture, a tint, a density and a mapping (see the module docstring)."""

    texture: str
    tint: Tuple[float, float, float] = (1.0, 1.0, 1.0)
    density: float = 100.0
    """Texels per metre at the default texture size (``"planar"`` mapping)."""
    mapping: str = "planar"


#: Door frames share one painted-wood look in every room, like real door frames.
DOOR_FRAME_MATERIAL = Material("painted/0", (0.75, 0.62, 0.48), 250.0)


# --- noise and drawing ------------------------------------------------------------------


def spectral_noise(rng: np.random.Generator, size: int, beta: float = 2.0, lo: float = 1.0,
                   aspect: float = 1.0) -> np.ndarray:
    """Tileable ``1 / f^beta`` noise (zero mean, unit std): detail at every scale.

    ``aspect > 1`` stretches the features along the first image axis (rows)."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None] * size / aspect
    fx = np.fft.rfftfreq(size)[None, :] * size
    f = np.sqrt(fx**2 + fy**2)
    amp = np.where(f >= lo, 1.0 / np.maximum(f, 1e-9) ** (beta / 2), 0.0)
    n = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(size, size))
    return ((n - n.mean()) / (n.std() + 1e-12)).astype(np.float32)


def _rgb(c: Sequence[float]) -> np.ndarray:
    return np.asarray(c, np.float32).reshape(1, 1, 3)


def _shade(base: Sequence[float], *terms: np.ndarray) -> np.ndarray:
    out = np.ones(terms[0].shape, np.float32) if terms else None
    for t in terms:
        out = out + t
    return np.clip(_rgb(base) * out[..., None], 0, 1)


@functools.lru_cache(maxsize=None)
def _blob_layer(size: int, variant: int) -> np.ndarray:
    """Multi-scale detail (cached per size and variant): soft-edged flecks, ellipses of
    random size 1-8 texels, aspect and angle, 35 % darker to 35 % lighter, about one
    per 30 texels: what feature detectors hold on to, irregular so that
    neighbourhoods are distinct."""
    rng = np.random.default_rng([0xB10B, size, variant])
    S = size
    count = S * S // 30
    layer = np.zeros((S, S), np.float32)
    ys, xs = rng.integers(0, S, count), rng.integers(0, S, count)
    rad = rng.choice([1, 1, 2, 2, 3, 4, 6, 8], count) * max(S // 512, 1)
    val = rng.uniform(-0.35, 0.35, count)
    minor = np.maximum((rad * rng.uniform(0.3, 1.0, count)).astype(int), 1)
    ang = rng.uniform(0, 180, count)
    for y, x, r, q, t, a in zip(ys.tolist(), xs.tolist(), rad.tolist(), minor.tolist(), ang.tolist(), val.tolist()):
        cv2.ellipse(layer, (x, y), (r, q), t, 0, 360, a, -1)
    return cv2.GaussianBlur(layer, (0, 0), 0.7)


def _blobs(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """The texture times ``1 +`` a detail layer (:func:`_blob_layer`), one of four,
    rolled, flipped and transposed at random per texture."""
    S = img.shape[0]
    layer = _blob_layer(S, int(rng.integers(4)))
    layer = np.roll(layer, (int(rng.integers(S)), int(rng.integers(S))), axis=(0, 1))
    if rng.random() < 0.5:
        layer = layer.T
    if rng.random() < 0.5:
        layer = layer[::-1]
    return np.clip(img * (1 + layer)[..., None], 0, 1)


def _speckles(rng: np.random.Generator, img: np.ndarray, count: int, dark: float = 0.5) -> np.ndarray:
    S = img.shape[0]
    ys, xs = rng.integers(0, S, count), rng.integers(0, S, count)
    rad = rng.integers(1, 3, count)
    out = img.copy()
    for y, x, r in zip(ys, xs, rad):
        f = float(rng.uniform(dark, 1.3))
        cv2.circle(out, (int(x), int(y)), int(r), tuple(float(v) for v in np.clip(out[y, x] * f, 0, 1)), -1)
    return out


# --- texture generators (rng, size) -> (S, S, 3) float in [0, 1] --------------------------


def _plaster(rng, S, base=(0.86, 0.84, 0.8), contrast=0.17):
    n1 = spectral_noise(rng, S, 1.8) * contrast * 0.6
    n2 = spectral_noise(rng, S, 0.9, lo=S / 16) * contrast * 0.5
    stains = np.clip(spectral_noise(rng, S, 3.0) - 1.4, 0, None) * -0.12
    img = _shade(base, n1, n2, stains)
    return _speckles(rng, img, S * S // 600, 0.55)


def _wallpaper(rng, S):
    base = _plaster(rng, S, (0.85, 0.83, 0.78), 0.12)
    ink = tuple(float(v) for v in rng.uniform(0.25, 0.6, 3))
    step = S // int(rng.choice([8, 10, 12]))
    shape = int(rng.integers(3))
    for gy in range(0, S, step):
        for gx in range(0, S, step):
            cx = gx + step // 2 + int(rng.integers(-step // 6, step // 6 + 1)) + (step // 2 if (gy // step) % 2 else 0)
            cy = gy + step // 2 + int(rng.integers(-step // 6, step // 6 + 1))
            r = int(step * rng.uniform(0.18, 0.32))
            if shape == 0:
                cv2.circle(base, (cx % S, cy), r, ink, -1)
                cv2.circle(base, (cx % S, cy), max(r // 2, 1), tuple(0.9 for _ in range(3)), -1)
            elif shape == 1:
                pts = np.array([[cx, cy - r], [cx + r, cy], [cx, cy + r], [cx - r, cy]]) % S
                cv2.fillConvexPoly(base, pts.astype(np.int32), ink)
            else:
                ang = float(rng.uniform(0, 180))
                cv2.ellipse(base, (cx % S, cy), (r, max(r // 3, 1)), ang, 0, 360, ink, -1)
    return np.clip(base, 0, 1)


def _wood(rng, S, tone=(0.62, 0.42, 0.25), plank=0.14):
    """Planks along u (columns): width ``plank`` of the tile, staggered ends, grain."""
    img = np.zeros((S, S, 3), np.float32)
    grain = spectral_noise(rng, S, 2.0, aspect=12.0)
    fine = spectral_noise(rng, S, 1.2, lo=S / 8, aspect=6.0)
    rows = max(int(round(1.0 / plank)), 2)
    edges = np.linspace(0, S, rows + 1).astype(int)
    for k in range(rows):
        t = _rgb(tone) * float(rng.uniform(0.8, 1.15))
        band = slice(edges[k], edges[k + 1])
        rings = np.sin(np.linspace(0, rng.uniform(8, 20) * np.pi, edges[k + 1] - edges[k]))[:, None]
        g = 1 + 0.18 * grain[band] + 0.08 * fine[band] + 0.06 * rings
        img[band] = t * g[..., None]
        img[edges[k] : edges[k] + 2] *= 0.45
        for x in (int(rng.integers(S)), int(rng.integers(S))):
            img[band, x : x + 2] *= 0.5
    return np.clip(img, 0, 1)


def _tiles(rng, S, base=(0.85, 0.85, 0.82), n=8):
    img = np.zeros((S, S, 3), np.float32)
    step = S // n
    noise = spectral_noise(rng, S, 1.5) * 0.06
    for i in range(n):
        for j in range(n):
            c = _rgb(base) * float(rng.uniform(0.85, 1.1))
            if rng.random() < 0.15:
                c = c * _rgb(rng.uniform(0.6, 1.0, 3))
            img[i * step : (i + 1) * step, j * step : (j + 1) * step] = c
    img *= (1 + noise)[..., None]
    grout = max(S // 128, 2)
    for k in range(0, S, step):
        img[k : k + grout] = 0.45
        img[:, k : k + grout] = 0.45
    return _speckles(rng, np.clip(img, 0, 1), S * S // 2000, 0.7)


def _carpet(rng, S, base=(0.5, 0.45, 0.4)):
    n = spectral_noise(rng, S, 1.6) * 0.2 + spectral_noise(rng, S, 0.3, lo=S / 6) * 0.15
    return _speckles(rng, _shade(base, n), S * S // 400, 0.6)


def _fabric(rng, S, base=(0.5, 0.5, 0.55)):
    u = np.arange(S, dtype=np.float32)
    period = S / int(rng.choice([4, 6, 8]))
    stripes_u = (np.floor(u / (period / 2)) % 2)[None, :]
    stripes_v = (np.floor(u / (period / 2)) % 2)[:, None]
    weave = np.sin(u * 2 * np.pi / 3)[None, :] * np.sin(u * 2 * np.pi / 3)[:, None] * 0.05
    plaid = 0.22 * (stripes_u + stripes_v - 1) + weave
    n = spectral_noise(rng, S, 1.8) * 0.12
    img = _shade(base, plaid, n)
    accent = _rgb(rng.uniform(0.3, 1.0, 3))
    thin = (np.abs((u % period) - period / 4) < 1.5)
    img[thin] = img[thin] * accent
    img[:, thin] = img[:, thin] * accent
    return np.clip(img, 0, 1)


def _painted(rng, S, base=(0.9, 0.88, 0.84)):
    n = spectral_noise(rng, S, 2.2, aspect=8.0) * 0.08 + spectral_noise(rng, S, 1.0, lo=S / 8) * 0.04
    img = _shade(base, n)
    step = S // int(rng.choice([2, 3, 4]))
    for k in range(step // 2, S, step):
        img[k : k + 3] *= 0.72
        img[:, k : k + 3] *= 0.72
    return _speckles(rng, img, S * S // 1500, 0.6)


def _metal(rng, S, base=(0.7, 0.72, 0.75)):
    n = spectral_noise(rng, S, 1.6, aspect=30.0) * 0.12 + spectral_noise(rng, S, 2.5) * 0.08
    g = np.linspace(-0.12, 0.12, S, dtype=np.float32)[:, None] * np.ones((1, S), np.float32)
    return _speckles(rng, _shade(base, n, g), S * S // 1500, 0.5)


def _leaves(rng, S):
    img = np.zeros((S, S, 3), np.float32) + _rgb((0.12, 0.28, 0.1))
    for _ in range(S * S // 300):
        x, y = int(rng.integers(S)), int(rng.integers(S))
        ax, ay = int(rng.integers(3, 10) * S / 256), int(rng.integers(2, 5) * S / 256)
        c = tuple(float(v) for v in np.array([0.15, 0.45, 0.12]) * rng.uniform(0.5, 1.5) + rng.uniform(-0.05, 0.05, 3))
        cv2.ellipse(img, (x, y), (max(ax, 1), max(ay, 1)), float(rng.uniform(0, 180)), 0, 360, c, -1)
    return np.clip(img, 0, 1)


def _spines(rng, S):
    """Rows of book spines: widths, colours, title bands, gaps (columns: along the shelf)."""
    img = np.zeros((S, S, 3), np.float32) + 0.08
    x = 0
    while x < S:
        w = int(rng.integers(max(S // 90, 2), max(S // 28, 4)))
        c = rng.uniform(0.1, 0.85, 3).astype(np.float32)
        top = int(rng.integers(0, S // 5))
        img[top:, x : x + w] = c
        for _ in range(int(rng.integers(1, 4))):
            y0 = int(rng.integers(top + 2, S - S // 12))
            img[y0 : y0 + int(rng.integers(S // 40, S // 12)), x + 1 : x + max(w - 1, 2)] = rng.uniform(0.6, 1.0, 3)
        img[top:, x : x + 1] *= 0.4
        x += w + int(rng.integers(0, 2))
    return np.clip(img * (1 + spectral_noise(rng, S, 1.5) * 0.06)[..., None], 0, 1)


def _rug(rng, S):
    c1, c2, c3 = (rng.uniform(0.15, 0.85, 3) for _ in range(3))
    img = _carpet(rng, S, tuple(c1))
    m = S // 12
    cv2.rectangle(img, (m, m), (S - m, S - m), tuple(float(v) for v in c2), max(S // 40, 2))
    cv2.rectangle(img, (2 * m, 2 * m), (S - 2 * m, S - 2 * m), tuple(float(v) for v in c3), max(S // 80, 1))
    for k in range(int(rng.integers(3, 7))):
        r = int(S * (0.08 + 0.05 * k))
        col = tuple(float(v) for v in (c2 if k % 2 else c3))
        pts = np.array([[S // 2, S // 2 - r], [S // 2 + r, S // 2], [S // 2, S // 2 + r], [S // 2 - r, S // 2]])
        cv2.polylines(img, [pts.astype(np.int32)], True, col, max(S // 60, 1))
    for _ in range(40):
        x, y = (int(v) for v in rng.integers(3 * m, S - 3 * m, 2))
        cv2.circle(img, (x, y), int(rng.integers(2, max(S // 50, 3))), tuple(float(v) for v in c2), -1)
    return np.clip(img * (1 + spectral_noise(rng, S, 1.4) * 0.08)[..., None], 0, 1)


def _poster(rng, S):
    img = np.zeros((S, S, 3), np.float32) + _rgb(rng.uniform(0.2, 0.95, 3))
    img *= (1 + spectral_noise(rng, S, 2.0) * 0.08)[..., None]
    for _ in range(int(rng.integers(8, 20))):
        c = tuple(float(v) for v in rng.uniform(0.0, 1.0, 3))
        k = int(rng.integers(3))
        x, y = (int(v) for v in rng.integers(0, S, 2))
        r = int(rng.integers(S // 20, S // 4))
        if k == 0:
            cv2.circle(img, (x, y), r, c, -1)
        elif k == 1:
            cv2.rectangle(img, (x, y), (x + r, y + int(rng.integers(S // 20, S // 3))), c, -1)
        else:
            cv2.line(img, (x, y), tuple(int(v) for v in rng.integers(0, S, 2)), c, int(rng.integers(2, S // 30 + 3)))
    y = int(S * 0.82)
    for _ in range(3):  # "text" lines
        x = S // 10
        while x < S * 0.9:
            w = int(rng.integers(S // 60, S // 20))
            cv2.rectangle(img, (x, y), (x + w, y + S // 40), (0.05, 0.05, 0.05), -1)
            x += w + S // 80
        y += S // 18
    return np.clip(img, 0, 1)


def _window(rng, S):
    """An outdoor view: sky with clouds, a skyline or hills, trees, a lawn."""
    v = np.linspace(0, 1, S, dtype=np.float32)[:, None]
    sky = np.concatenate([0.45 + 0.35 * v, 0.62 + 0.25 * v, 0.95 - 0.1 * v], axis=1)[:, None, :] * np.ones((1, S, 1), np.float32)
    clouds = np.clip(spectral_noise(rng, S, 2.6, aspect=0.4) * 0.6 + 0.2, 0, 1)[..., None]
    img = sky * (1 - 0.8 * clouds) + 0.95 * 0.8 * clouds
    horizon = int(S * rng.uniform(0.5, 0.65))
    x = 0
    while x < S:  # buildings
        w = int(rng.integers(S // 12, S // 5))
        h = int(rng.integers(S // 10, S // 3))
        c = tuple(float(t) for t in rng.uniform(0.35, 0.8, 3))
        cv2.rectangle(img, (x, horizon - h), (x + w, horizon), c, -1)
        for wy in range(horizon - h + S // 40, horizon - S // 40, S // 25):
            for wx in range(x + S // 60, x + w - S // 60, S // 30):
                cv2.rectangle(img, (wx, wy), (wx + S // 80, wy + S // 60), (0.2, 0.25, 0.3), -1)
        x += w + int(rng.integers(0, S // 20))
    img[horizon:] = _rgb((0.25, 0.5, 0.2)) * (1 + spectral_noise(rng, S, 1.5)[horizon:] * 0.2)[..., None]
    for _ in range(int(rng.integers(3, 7))):  # trees
        tx = int(rng.integers(S))
        r = int(rng.integers(S // 16, S // 7))
        cv2.rectangle(img, (tx - S // 100, horizon - r // 2), (tx + S // 100, horizon + S // 30), (0.3, 0.2, 0.1), -1)
        cv2.circle(img, (tx, horizon - r), r, (0.1, float(rng.uniform(0.3, 0.45)), 0.1), -1)
    return np.clip(img, 0, 1)


#: Photographs bundled with scikit-image that load without a network.
PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "hubble_deep_field", "immunohistochemistry",
          "retina", "camera", "moon", "coins", "clock", "brick", "grass", "gravel")


def _photo(name: str, S: int) -> np.ndarray:
    try:
        import skimage.data as data

        img = np.asarray(getattr(data, name)())
    except Exception:  # scikit-image missing or the image absent: a poster instead
        return _poster(np.random.default_rng(abs(hash(name)) % 2**32), S)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3].astype(np.float32) / 255.0
    return cv2.resize(img, (S, S), interpolation=cv2.INTER_AREA)


def _gen(fn: Callable, n: int, **palette) -> Dict[str, Tuple[Callable, dict]]:
    return {f"{fn.__name__.strip('_')}/{k}": (fn, {}) for k in range(n)}


#: Texture name -> (generator, keyword arguments). Generators take (rng, size).
CATALOGUE: Dict[str, Tuple[Callable, dict]] = {}
for _fn, _n in ((_plaster, 6), (_wallpaper, 6), (_wood, 6), (_tiles, 4), (_carpet, 3), (_fabric, 6),
                (_painted, 4), (_metal, 2), (_leaves, 2), (_spines, 4), (_rug, 5), (_poster, 10),
                (_window, 4)):
    CATALOGUE.update(_gen(_fn, _n))
for _p in PHOTOS:
    CATALOGUE[f"photo/{_p}"] = (None, {})  # type: ignore[assignment]


def catalogue_names(prefix: str) -> List[str]:
    """Catalogue textures whose name starts with ``prefix`` (e.g. ``"wood/"``)."""
    return [k for k in CATALOGUE if k.startswith(prefix)]


@functools.lru_cache(maxsize=None)
def texture_image(name: str, size: int = TEXTURE_SIZE) -> np.ndarray:
    """The ``(size, size, 3)`` uint8 image of a catalogue texture (cached)."""
    if name not in CATALOGUE:
        raise KeyError(f"texture {name!r} is not in the catalogue")
    if name.startswith("photo/"):
        img = _photo(name.split("/", 1)[1], size)
    else:
        fn, kw = CATALOGUE[name]
        k = int(name.rsplit("/", 1)[1])
        seed = int.from_bytes(name.split("/")[0].encode()[:6].ljust(6, b"\0"), "little")
        rng = np.random.default_rng([seed, k, size])
        img = fn(rng, size, **kw)
        if not name.startswith(("poster/", "window/", "spines/")):
            img = _blobs(rng, img)
    return np.ascontiguousarray(np.rint(np.clip(img, 0, 1) * 255).astype(np.uint8))


# --- atlas ---------------------------------------------------------------------------------


class TextureAtlas:
    """The textures of one world with their mip levels, packed into one flat array."""

    def __init__(self, names: Sequence[str], size: int = TEXTURE_SIZE) -> None:
        self.names = tuple(names)
        self.size = int(size)
        chunks: List[np.ndarray] = []
        offsets = np.zeros((len(self.names), MIP_LEVELS), np.int64)
        pos = 0
        for t, name in enumerate(self.names):
            img = texture_image(name, self.size)
            for lvl in range(MIP_LEVELS):
                offsets[t, lvl] = pos
                chunks.append(img.reshape(-1, 3))
                pos += img.shape[0] * img.shape[1]
                img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
        self.texels = np.concatenate(chunks) if chunks else np.zeros((1, 3), np.uint8)
        self.offsets = offsets

    def index(self, name: str) -> int:
        return self.names.index(name)

    def sample(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray,
               footprint: Optional[np.ndarray] = None, bilinear: bool = True) -> np.ndarray:
        """Colours ``(N, 3)`` float32 in ``[0, 255]`` at level-0 coordinates ``(u, v)``
        of textures ``tex``: bilinear between the four nearest texels of the mip level
        that ``footprint`` (texels of level 0 one pixel covers) selects."""
        if footprint is None:
            lvl = np.zeros(len(u), np.int64)
        else:
            lvl = np.clip(np.floor(np.log2(np.maximum(footprint, 1.0))), 0, MIP_LEVELS - 1).astype(np.int64)
        s = np.int64(self.size) >> lvl
        base = self.offsets[tex, lvl]
        m = s - 1
        inv = np.ldexp(np.float32(1.0), -lvl.astype(np.int32)).astype(np.float32)
        ul = np.asarray(u, np.float32) * inv
        vl = np.asarray(v, np.float32) * inv
        if not bilinear:
            idx = base + (np.floor(vl).astype(np.int64) & m) * s + (np.floor(ul).astype(np.int64) & m)
            return np.take(self.texels, idx, axis=0).astype(np.float32)
        ul -= np.float32(0.5)
        vl -= np.float32(0.5)
        u0, v0 = np.floor(ul), np.floor(vl)
        fu, fv = (ul - u0)[:, None], (vl - v0)[:, None]
        u0, v0 = u0.astype(np.int64), v0.astype(np.int64)
        ua, ub = u0 & m, (u0 + 1) & m
        va, vb = (v0 & m) * s + base, ((v0 + 1) & m) * s + base
        t = self.texels
        top = np.take(t, va + ua, axis=0) * (1 - fu) + np.take(t, va + ub, axis=0) * fu
        bot = np.take(t, vb + ua, axis=0) * (1 - fu) + np.take(t, vb + ub, axis=0) * fu
        return top * (1 - fv) + bot * fv


def face_uv(vertices: np.ndarray, faces: np.ndarray, density: float, rotation: np.ndarray,
            offset: Sequence[float]) -> np.ndarray:
    """Planar mapping ``(F, 2, 4)``: ``u = M[0] . [p, 1]``, ``v = M[1] . [p, 1]`` (texels).

    Horizontal faces use the part's local x / y (``rotation``, 3x3); vertical faces
    run along the face (horizontal) and down."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    R = np.asarray(rotation, float)
    flat = np.abs(n[:, 2]) > 0.7
    U = np.where(flat[:, None], R[:, 0][None], np.cross(np.array([0.0, 0.0, 1.0]), n))
    U /= np.maximum(np.linalg.norm(U, axis=1, keepdims=True), 1e-12)
    V = np.where(flat[:, None], R[:, 1][None], np.array([0.0, 0.0, -1.0])[None])
    M = np.zeros((len(faces), 2, 4))
    M[:, 0, :3] = U * density
    M[:, 1, :3] = V * density
    M[:, 0, 3] = offset[0]
    M[:, 1, 3] = offset[1]
    return M


def fit_uv(n_faces: int, origin: Sequence[float], u_axis: Sequence[float], v_axis: Sequence[float],
           size: int) -> np.ndarray:
    """``"fit"`` mapping ``(F, 2, 4)``: the rectangle ``origin + a u_axis + b v_axis``
    (``a, b`` in ``[0, 1]``) shows the whole texture once."""
    o, U, V = (np.asarray(x, float) for x in (origin, u_axis, v_axis))
    M = np.zeros((n_faces, 2, 4))
    for row, A in ((0, U), (1, V)):
        g = A / (A @ A) * size
        M[:, row, :3] = g
        M[:, row, 3] = -(g @ o)
    return M
