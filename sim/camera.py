"""The phone's forward camera: intrinsics with radial-tangential distortion, mounting, and a pybullet renderer.

Camera frame C is optical: x right, y down, z forward. It looks along body b1 (FRD body), so
R_bc = [b2 | b3 | b1] as columns: z_c -> b1, x_c -> b2, y_c -> b3.
Pixel coordinates follow OpenCV: pixel (0, 0) is the centre of the top-left pixel.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as p

from sim.frames import D

R_BC = np.array([[0.0, 0.0, 1.0],
                 [1.0, 0.0, 0.0],
                 [0.0, 1.0, 0.0]])
"""Rotation camera optical -> FRD body (columns: x_c, y_c, z_c in the body)."""


class CameraModelError(ValueError):
    """Bad camera parameters or inputs."""


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera with OpenCV radial-tangential (plumb bob, 4 coefficients) distortion.

    The focal length comes from the horizontal FOV of the *undistorted* pinhole model:
    fx = fy = (width / 2) / tan(hfov / 2); the principal point is the image centre ((W-1)/2, (H-1)/2).
    Defaults: 320 x 240, 70 deg, a phone-like barrel distortion, 30 Hz, 20 ms processing latency,
    mounted 5 cm ahead of the body origin looking along b1.
    """

    width: int = 320
    """Image width [px]."""
    height: int = 240
    """Image height [px]."""
    hfov_deg: float = 70.0
    """Horizontal field of view of the undistorted pinhole model [deg]."""
    k1: float = -0.28
    """Radial distortion coefficient r^2."""
    k2: float = 0.07
    """Radial distortion coefficient r^4."""
    p1: float = 2e-4
    """Tangential distortion coefficient."""
    p2: float = 2e-5
    """Tangential distortion coefficient."""
    p_bc: tuple[float, float, float] = (0.05, 0.0, 0.0)
    """Camera centre in the FRD body frame [m]."""
    rate_hz: float = 30.0
    """Frame rate [Hz]."""
    latency_s: float = 0.02
    """Processing latency: a frame captured at t is available at t + latency [s]."""

    def __post_init__(self) -> None:
        if not (isinstance(self.width, (int, np.integer)) and isinstance(self.height, (int, np.integer))
                and self.width >= 16 and self.height >= 16):
            raise CameraModelError(f"width and height must be ints >= 16, got {self.width!r} x {self.height!r}")
        if not 1.0 < self.hfov_deg < 170.0:
            raise CameraModelError(f"hfov_deg must be in (1, 170), got {self.hfov_deg}")
        if self.rate_hz <= 0 or self.latency_s < 0:
            raise CameraModelError(f"rate_hz must be > 0 and latency_s >= 0, got {self.rate_hz}, {self.latency_s}")
        if len(self.p_bc) != 3 or not all(math.isfinite(float(v)) for v in self.p_bc):
            raise CameraModelError(f"p_bc must be 3 finite numbers, got {self.p_bc!r}")
        # The radial map r -> r (1 + k1 r^2 + k2 r^4) must be monotonic over the image, or it cannot be inverted.
        xm, ym = (self.width / 2) / self.fx, (self.height / 2) / self.fy
        r2 = 1.3 * (xm * xm + ym * ym)
        if 1 + 3 * self.k1 * r2 + 5 * self.k2 * r2 * r2 <= 0.05:
            raise CameraModelError(f"distortion k1={self.k1}, k2={self.k2} folds over inside the image")

    @classmethod
    def vga(cls, **kw) -> "CameraModel":
        """The 640 x 480 option (same FOV and distortion)."""
        return cls(width=640, height=480, **kw)

    # intrinsics -----------------------------------------------------------------------------------------
    @property
    def fx(self) -> float:
        """Focal length [px]."""
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        """Focal length [px] (square pixels)."""
        return self.fx

    @property
    def cx(self) -> float:
        """Principal point x [px]."""
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        """Principal point y [px]."""
        return (self.height - 1) / 2.0

    @property
    def K(self) -> np.ndarray:
        """Camera matrix (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """OpenCV distortion vector (k1, k2, p1, p2), shape (4,)."""
        return np.array([self.k1, self.k2, self.p1, self.p2])

    @property
    def period_s(self) -> float:
        """Time between frames [s]."""
        return 1.0 / self.rate_hz

    # mounting ------------------------------------------------------------------------------------------
    @property
    def R_bc(self) -> np.ndarray:
        """Rotation camera -> body (3, 3)."""
        return R_BC.copy()

    @property
    def T_bc(self) -> np.ndarray:
        """Camera pose in the body, homogeneous (4, 4)."""
        T = np.eye(4)
        T[:3, :3] = R_BC
        T[:3, 3] = self.p_bc
        return T

    def camera_pose(self, R_wb: np.ndarray, p_wb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body pose in the world -> camera pose (R_wc (3, 3), p_wc (3,)) in the world."""
        R_wb = np.asarray(R_wb, float)
        return R_wb @ R_BC, np.asarray(p_wb, float) + R_wb @ np.asarray(self.p_bc)

    # projection ----------------------------------------------------------------------------------------
    def distort(self, xn: np.ndarray) -> np.ndarray:
        """Undistorted normalised points (N, 2) -> distorted normalised points (N, 2)."""
        xn = np.asarray(xn, float)
        x, y = xn[..., 0], xn[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + self.k2 * r2)
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort_normalised(self, xd: np.ndarray, iterations: int = 30) -> np.ndarray:
        """Distorted normalised points (N, 2) -> undistorted normalised points (N, 2) (Newton iteration)."""
        xd = np.asarray(xd, float)
        x = xd.copy()
        h = 1e-6
        for _ in range(iterations):
            f = self.distort(x) - xd
            # Jacobian of distort by central differences (cheap: vectorised 2x2 per point)
            jx = (self.distort(x + [h, 0.0]) - self.distort(x - [h, 0.0])) / (2 * h)
            jy = (self.distort(x + [0.0, h]) - self.distort(x - [0.0, h])) / (2 * h)
            a, c = jx[..., 0], jx[..., 1]
            b, d = jy[..., 0], jy[..., 1]
            det = a * d - b * c
            dx = (d * f[..., 0] - b * f[..., 1]) / det
            dy = (-c * f[..., 0] + a * f[..., 1]) / det
            x = x - np.stack([dx, dy], axis=-1)
            if np.max(np.abs(f)) < 1e-12:
                break
        return x

    def pixels_to_normalised(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> undistorted normalised image coordinates (N, 2)."""
        uv = np.asarray(uv, float)
        xd = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)
        return self.undistort_normalised(xd)

    def project(self, p_c: np.ndarray) -> np.ndarray:
        """Points in the camera frame (N, 3) or (3,) [m] -> distorted pixels (N, 2) or (2,).

        Same model as ``cv2.projectPoints(p_c, 0, 0, K, dist_coeffs)``. Points need z > 0 to be meaningful.
        """
        p_c = np.asarray(p_c, float)
        if p_c.shape[-1] != 3:
            raise CameraModelError(f"p_c must have shape (N, 3) or (3,), got {p_c.shape}")
        xn = p_c[..., :2] / p_c[..., 2:3]
        xd = self.distort(xn)
        return np.stack([self.fx * xd[..., 0] + self.cx, self.fy * xd[..., 1] + self.cy], axis=-1)

    def project_world(self, p_w: np.ndarray, R_wc: np.ndarray, p_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> (distorted pixels (N, 2), depth z_c (N,)) for a camera at (R_wc, p_wc)."""
        p_c = (np.asarray(p_w, float) - np.asarray(p_wc, float)) @ np.asarray(R_wc, float)
        return self.project(p_c), p_c[..., 2]

    def in_image(self, uv: np.ndarray, border: float = 0.0) -> np.ndarray:
        """Boolean mask (N,): pixel centres inside the image, at least ``border`` px from the edge."""
        uv = np.asarray(uv, float)
        return ((uv[..., 0] >= -0.5 + border) & (uv[..., 0] <= self.width - 0.5 - border)
                & (uv[..., 1] >= -0.5 + border) & (uv[..., 1] <= self.height - 0.5 - border))


@dataclass(frozen=True, eq=False)
class CameraImage:
    """One rendered frame: grayscale (H, W) uint8, optional RGB (H, W, 3) uint8, captured at t_capture [s]."""

    frame_index: int
    t_capture: float
    gray: np.ndarray
    rgb: np.ndarray | None = None


@dataclass(frozen=True)
class RenderOptions:
    """Renderer options (defaults in brackets)."""

    noise_sigma: float = 2.0
    """Gaussian pixel noise [grey levels] added after the distortion warp [2.0]; 0 disables it."""
    render_scale: float = 0.8
    """Pinhole render focal length / output focal length [0.8]. 1.0 keeps full detail at the image centre but
    renders about 1.8x the output's pixels (barrel distortion needs a wider pinhole FOV); 0.8 renders about the
    output's pixel count (the distorted periphery is compressed anyway)."""
    near: float = 0.02
    """Near clip plane [m]."""
    far: float = 30.0
    """Far clip plane [m]."""
    ambient: float = 0.75
    """Ambient light coefficient of the tiny renderer."""
    diffuse: float = 0.35
    """Diffuse light coefficient of the tiny renderer."""


class RenderedCamera:
    """Renders the camera's distorted grayscale image of a pybullet world (ER_TINY_RENDERER).

    A pinhole image with the undistorted focal length (times ``render_scale``) and a FOV large enough to cover
    every distorted pixel is rendered, then warped with precomputed ``cv2.remap`` maps into the distorted image.
    """

    def __init__(self, client_id: int, model: CameraModel, options: RenderOptions = RenderOptions(),
                 seed: int | None = 0) -> None:
        if options.render_scale <= 0 or options.noise_sigma < 0:
            raise CameraModelError(f"render_scale must be > 0 and noise_sigma >= 0, got {options}")
        self.client_id = int(client_id)
        self.model = model
        self.options = options
        self.rng = np.random.default_rng(seed)
        m = model
        # Every distorted pixel centre, as an undistorted normalised point.
        u, v = np.meshgrid(np.arange(m.width, dtype=float), np.arange(m.height, dtype=float))
        xn = m.pixels_to_normalised(np.stack([u, v], axis=-1).reshape(-1, 2))
        f_r = m.fx * options.render_scale
        half_w = math.ceil(np.max(np.abs(xn[:, 0])) * f_r + 1.5)
        half_h = math.ceil(np.max(np.abs(xn[:, 1])) * f_r + 1.5)
        self.render_width, self.render_height = 2 * half_w, 2 * half_h
        self.render_f = f_r
        # Where the optical axis lands in the pinhole render (OpenCV pixel-centre coordinates). pybullet's tiny
        # renderer samples each pixel at its corner, not its centre, and flips rows: the axis lands at
        # (W/2, H/2 - 1), half a pixel off the symmetric centre in each direction (measured with point markers).
        crx, cry = self.render_width / 2.0, self.render_height / 2.0 - 1.0
        self._mx = (xn[:, 0] * f_r + crx).reshape(m.height, m.width).astype(np.float32)
        self._my = (xn[:, 1] * f_r + cry).reshape(m.height, m.width).astype(np.float32)
        self.map1, self.map2 = cv2.convertMaps(self._mx, self._my, cv2.CV_16SC2)
        vfov_deg = math.degrees(2.0 * math.atan((self.render_height / 2.0) / f_r))
        self.projection = p.computeProjectionMatrixFOV(
            fov=vfov_deg, aspect=self.render_width / self.render_height, nearVal=options.near, farVal=options.far)
        self._bands: dict[tuple[int, int], _Band] = {}

    def band(self, index: int, count: int) -> "_Band":
        """Band ``index`` of ``count``: output rows [row0, row1) (equal split of the image height), the pinhole
        rows they sample (with the bilinear warp's margin), that strip's projection and its warp maps."""
        key = (int(index), int(count))
        if not 0 <= key[0] < key[1] or key[1] > self.model.height:
            raise CameraModelError(f"band {index} of {count}: need 0 <= index < count <= {self.model.height}")
        if key not in self._bands:
            self._bands[key] = self._make_band(*key)
        return self._bands[key]

    def _make_band(self, index: int, count: int) -> "_Band":
        h = self.model.height
        row0, row1 = index * h // count, (index + 1) * h // count
        my = self._my[row0:row1]
        if count == 1:
            r0, r1, projection = 0, self.render_height, self.projection
        else:
            r0 = max(0, int(math.floor(float(my.min()))) - 1)
            r1 = min(self.render_height, int(math.floor(float(my.max()))) + 3)
            # the full frustum's rows [r0, r1): the tiny renderer then samples the same rays as in the full
            # render (pixel-identical but for a few texel-boundary roundings, measured ~1e-5 of the pixels)
            n, f = self.options.near, self.render_f
            half_w, half_h = self.render_width / 2.0, self.render_height / 2.0
            projection = p.computeProjectionMatrix(-n * half_w / f, n * half_w / f, n * (half_h - r1) / f,
                                                   n * (half_h - r0) / f, n, self.options.far)
        map1, map2 = cv2.convertMaps(self._mx[row0:row1], my - np.float32(r0), cv2.CV_16SC2)
        return _Band(row0, row1, r0, r1, list(projection), map1, map2)

    def view_matrix(self, R_wc: np.ndarray, p_wc: np.ndarray) -> list[float]:
        """pybullet view matrix (16 floats) for a camera pose in the NED world."""
        R_wc = np.asarray(R_wc, float)
        eye = D @ np.asarray(p_wc, float)
        forward = D @ R_wc[:, 2]
        up = -(D @ R_wc[:, 1])
        return p.computeViewMatrix(eye.tolist(), (eye + forward).tolist(), up.tolist())

    def render_pinhole(self, R_wc: np.ndarray, p_wc: np.ndarray, band: "_Band | None" = None) -> np.ndarray:
        """The undistorted pinhole RGBA render (render_height, render_width, 4) uint8, or only the rows
        [band.pin0, band.pin1) of it."""
        o = self.options
        rows = self.render_height if band is None else band.pin1 - band.pin0
        projection = self.projection if band is None else band.projection
        _, _, rgba, _, _ = p.getCameraImage(
            self.render_width, rows, viewMatrix=self.view_matrix(R_wc, p_wc),
            projectionMatrix=projection, renderer=p.ER_TINY_RENDERER, shadow=0,
            lightDirection=[0.4, -0.3, 1.0], lightAmbientCoeff=o.ambient, lightDiffuseCoeff=o.diffuse,
            lightSpecularCoeff=0.0, flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self.client_id)
        return np.asarray(rgba, dtype=np.uint8).reshape(rows, self.render_width, 4)

    def warp(self, img: np.ndarray) -> np.ndarray:
        """Pinhole render (any channels) -> distorted image of the model's size."""
        return cv2.remap(img, self.map1, self.map2, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    def add_noise(self, gray: np.ndarray, rng: np.random.Generator | None, rows: slice = slice(None)) -> np.ndarray:
        """Add Gaussian pixel noise (options.noise_sigma grey levels) from ``rng`` (default: own generator).

        ``gray`` holds the image rows ``rows``; the draw is always the whole image's, so a band gets exactly the
        noise it has in the whole frame."""
        if self.options.noise_sigma <= 0:
            return gray
        rng = self.rng if rng is None else rng
        shape = (self.model.height, self.model.width)
        noise = rng.standard_normal(shape, dtype=np.float32)[rows]
        noisy = gray.astype(np.float32) + noise * self.options.noise_sigma
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    def render(self, R_wc: np.ndarray, p_wc: np.ndarray, rng: np.random.Generator | None = None,
               rgb: bool = False, band: tuple[int, int] = (0, 1)) -> tuple[np.ndarray, np.ndarray | None]:
        """Render at the camera pose (R_wc (3, 3), p_wc (3,) NED) -> (gray (h, W) uint8, rgb (h, W, 3) or None),
        h the rows of ``band`` = (index, count) (the whole image by default; see :meth:`band`).

        Noise comes from ``rng`` if given, else from the camera's own generator.
        """
        b = self.band(*band)
        rgba = self.render_pinhole(R_wc, p_wc, None if band[1] == 1 else b)
        gray = cv2.remap(cv2.cvtColor(rgba, cv2.COLOR_RGBA2GRAY), b.map1, b.map2, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        gray = self.add_noise(gray, rng, slice(b.row0, b.row1))
        color = None
        if rgb:
            color = cv2.remap(np.ascontiguousarray(rgba[:, :, :3]), b.map1, b.map2, interpolation=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
        return gray, color


@dataclass(frozen=True, eq=False)
class _Band:
    """A horizontal strip of the output image and the pinhole strip it is warped from."""

    row0: int
    """First output row."""
    row1: int
    """One past the last output row."""
    pin0: int
    """First pinhole row rendered."""
    pin1: int
    """One past the last pinhole row rendered."""
    projection: list
    """The strip's pybullet projection matrix (16 floats)."""
    map1: np.ndarray
    map2: np.ndarray
