"""Deterministic procedural textures for the rooms, cached as PNG files for pybullet's ``loadTexture``.

Every texture is a pure function of (kind, seed, size): seeded numpy, no downloads. All textures are periodic
(seamless), so they can be tiled over a surface with UVs above 1.

Kinds:
- ``natural``: multi-scale band-limited noise + random grey blobs + gravel, histogram-equalised (high contrast,
  hundreds of Shi-Tomasi corners when rendered at 320 x 240).
- ``stripes``: repeated vertical lines (the CES backdrop): strong edges, few corners.
- ``plain``: a plain-ish, low-contrast surface (curtains).
- ``white``: uniform white (tests, markers).
- ``skyline``: the CES backdrop, a city skyline drawn in repeated vertical lines (window columns of buildings of
  random widths and heights) with only a few good features: the roof corners and a few lit signs. One tile is
  meant to span the backdrop's height (the buildings stand on the bottom edge, v = 0); periodic along u only.
- ``carpet``: a stage floor's low-contrast carpet (faint fine-grained noise: weak corners).
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

KINDS = ("natural", "stripes", "plain", "white", "skyline", "carpet")
_VERSION = "4"  # bump when a generator changes, so stale caches are not reused


class TextureError(ValueError):
    """Bad texture request (unknown kind, bad size)."""


def _periodic_noise(rng: np.random.Generator, size: int, min_wavelength: float, max_wavelength: float,
                    beta: float = 1.0) -> np.ndarray:
    """Periodic band-limited noise via the FFT: amplitude ~ 1/f^beta for wavelengths in [min, max] texels.

    Returns (size, size) float64 with zero mean and unit standard deviation.
    """
    f = np.fft.fftfreq(size)
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    band = (fr >= 1.0 / max_wavelength) & (fr <= 1.0 / min_wavelength)
    amp = np.zeros_like(fr)
    amp[band] = fr[band] ** (-beta)
    phase = rng.uniform(0.0, 2.0 * np.pi, fr.shape)
    spec = amp * np.exp(1j * phase)
    img = np.real(np.fft.ifft2(spec))
    img -= img.mean()
    s = img.std()
    return img / s if s > 0 else img


def _draw_wrapped_ellipses(img: np.ndarray, rng: np.random.Generator, count: int, r_min: float, r_max: float,
                           lo: int, hi: int) -> None:
    """Draw filled ellipses with random grey levels in [lo, hi], wrapped at the borders (keeps it periodic)."""
    n = img.shape[0]
    for _ in range(count):
        c = rng.uniform(0, n, 2)
        axes = rng.uniform(r_min, r_max, 2)
        angle = float(rng.uniform(0, 180))
        grey = int(rng.integers(lo, hi + 1))
        for dx in (-n, 0, n):
            for dy in (-n, 0, n):
                cx, cy = c[0] + dx, c[1] + dy
                if -r_max <= cx <= n + r_max and -r_max <= cy <= n + r_max:
                    cv2.ellipse(img, (int(round(cx)), int(round(cy))),
                                (max(1, int(round(axes[0]))), max(1, int(round(axes[1])))),
                                angle, 0, 360, grey, thickness=-1, lineType=cv2.LINE_8)


def _natural(rng: np.random.Generator, size: int) -> np.ndarray:
    """Stone/gravel-like texture, uint8 (size, size)."""
    s = size / 256.0
    base = (_periodic_noise(rng, size, 10 * s, 128 * s, beta=0.8)
            + 0.6 * _periodic_noise(rng, size, 10 * s, 24 * s, beta=0.5))
    img = np.clip(128 + 40 * base, 0, 255).astype(np.uint8)
    _draw_wrapped_ellipses(img, rng, int(70), 7 * s, 18 * s, 0, 255)  # stones
    _draw_wrapped_ellipses(img, rng, int(200), 4 * s, 7 * s, 0, 255)  # gravel
    img = cv2.GaussianBlur(img, (0, 0), 1.5 * s, borderType=cv2.BORDER_WRAP)
    img = cv2.equalizeHist(img)
    return img


def _stripes(rng: np.random.Generator, size: int) -> np.ndarray:
    """Repeated vertical lines: dark lines on a light backdrop, a faint vertical shading. uint8 (size, size)."""
    period = size // 4
    width = max(2, period // 4)
    x = np.arange(size)
    phase = int(rng.integers(0, period))
    cols = np.where(((x + phase) % period) < width, 40.0, 215.0)
    cols += rng.normal(0.0, 3.0, size)  # column-wise only: no vertical gradient, so no corners in the texture
    img = np.tile(cols[None, :], (size, 1))
    return np.clip(img, 0, 255).astype(np.uint8)


def _plain(rng: np.random.Generator, size: int) -> np.ndarray:
    """Plain-ish dark grey surface with faint smooth variation. uint8 (size, size)."""
    img = 70.0 + 5.0 * _periodic_noise(rng, size, size / 8, size, beta=1.0)
    return np.clip(img, 0, 255).astype(np.uint8)


def _skyline(rng: np.random.Generator, size: int) -> np.ndarray:
    """City skyline of striped buildings on a light sky, uint8 (size, size); row 0 is the top (sky). Lengths are
    in fractions of the tile (3 m on the CES stage): window columns 15-30 cm apart, buildings 30-80 cm wide."""
    sky = np.linspace(235.0, 205.0, size)[:, None] * np.ones((1, size))
    img = sky.copy()
    x0 = 0
    widths = []
    while x0 < size:  # buildings side by side, wrapped so the tile is periodic along u
        w = int(rng.uniform(0.10, 0.27) * size)
        widths.append(w)
        x0 += w
    x0 = int(rng.integers(0, size))
    for w in widths:
        top = int(rng.uniform(0.08, 0.65) * size)  # building height 35-92 % of the tile
        facade = float(rng.uniform(120, 170))
        period = max(4, int(rng.uniform(0.05, 0.10) * size))
        line = max(2, period // 3)
        cols = (np.arange(w) % period) < line
        shade = np.where(cols, facade - rng.uniform(60, 90), facade)
        xs = (x0 + np.arange(w)) % size
        img[top:, xs] = shade[None, :]
        x0 += w
    for _ in range(int(rng.integers(4, 8))):  # a few lit signs: the good features
        h, w = (rng.uniform(0.02, 0.05, 2) * size).astype(int) + 2
        y, x = int(rng.uniform(0.35, 0.9) * size), int(rng.integers(0, size))
        img[y:y + h, (x + np.arange(w)) % size] = float(rng.uniform(235, 255))
    pad = 8
    wide = np.concatenate([img[:, -pad:], img, img[:, :pad]], axis=1)  # wrap along u by hand
    img = cv2.GaussianBlur(wide, (0, 0), max(0.6, size / 1024.0), borderType=cv2.BORDER_REFLECT)[:, pad:-pad]
    return np.clip(img, 0, 255).astype(np.uint8)


def _carpet(rng: np.random.Generator, size: int) -> np.ndarray:
    """Low-contrast carpet: grey 85 with fine noise of std 9 levels, uint8 (size, size)."""
    s = size / 256.0
    img = 85.0 + 9.0 * _periodic_noise(rng, size, 3 * s, 24 * s, beta=0.5)
    return np.clip(img, 0, 255).astype(np.uint8)


def generate(kind: str, seed: int = 0, size: int = 256) -> np.ndarray:
    """The texture as a uint8 RGB array (size, size, 3). Deterministic in (kind, seed, size)."""
    if kind not in KINDS:
        raise TextureError(f"unknown texture kind {kind!r}; valid kinds: {', '.join(KINDS)}")
    if not (isinstance(size, (int, np.integer)) and 16 <= size <= 4096 and size % 4 == 0):
        raise TextureError(f"texture size must be an int in [16, 4096], multiple of 4; got {size!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), KINDS.index(kind), int(size)]))
    if kind == "natural":
        grey = _natural(rng, size)
    elif kind == "stripes":
        grey = _stripes(rng, size)
    elif kind == "plain":
        grey = _plain(rng, size)
    elif kind == "skyline":
        grey = _skyline(rng, size)
    elif kind == "carpet":
        grey = _carpet(rng, size)
    else:
        grey = np.full((size, size), 255, np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


def cache_root() -> Path:
    """Folder that holds the cached texture (and mesh) files."""
    return Path(tempfile.gettempdir()) / "phonepilot-textures"


def _atomic_folder(key: str, filename: str, write) -> Path:
    """Return cache_root()/<hash(key)>/filename, creating it atomically with ``write(path)`` if missing."""
    digest = hashlib.sha256(f"{_VERSION}:{key}".encode()).hexdigest()[:20]
    final_dir = cache_root() / digest
    final = final_dir / filename
    if final.is_file():
        return final
    cache_root().mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{digest}-", dir=cache_root()))
    try:
        write(tmp_dir / filename)
        try:
            os.rename(tmp_dir, final_dir)  # atomic; fails if another process won the race
        except OSError:
            if not final.is_file():
                raise
    finally:
        if tmp_dir.exists():
            for f in tmp_dir.iterdir():
                f.unlink()
            tmp_dir.rmdir()
    return final


def texture_path(kind: str, seed: int = 0, size: int = 256) -> Path:
    """Path of the cached PNG for (kind, seed, size), generated on first use (safe across processes)."""
    def write(path: Path) -> None:
        rgb = generate(kind, seed, size)
        if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write texture {path}")

    if kind not in KINDS:
        raise TextureError(f"unknown texture kind {kind!r}; valid kinds: {', '.join(KINDS)}")
    return _atomic_folder(f"texture:{kind}:{int(seed)}:{int(size)}", "texture.png", write)


def cached_text_file(content: str, filename: str) -> Path:
    """Write ``content`` (e.g. an OBJ mesh) once into the cache, keyed by its hash; return its path."""
    def write(path: Path) -> None:
        path.write_text(content)

    return _atomic_folder(f"file:{filename}:{content}", filename, write)
