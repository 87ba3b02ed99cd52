"""Synthetic stereo scenes with exact geometry: a rectified rig looking at textured planes.

Conventions
- World frame = the left camera at ``t = 0``: x right, y down, z forward, metres.
- Camera pose ``X_world = C(t) + R(t) X_cam``; the right camera is the left one shifted by the
  baseline along its own x axis, so a point at depth ``Z`` is seen ``d = f b / Z`` pixels further
  left in the right image (``x_right = x_left - d``).
- Rectified pixel ``(x, y)`` (column, row; real-valued) looks along ``((x - cx) / f, (y - cy) / f, 1)``.
  The raw sensor pixel at integer ``(xr, yr)`` sees rectified position ``rectify_map[yr, xr]``
  (DSEC's convention); with ``distortion = 0`` that map is the identity.
- Surfaces: id 0 is a large slightly tilted background plane (static); ids ``1..J`` are
  fronto-parallel textured rectangles / ellipses at their own depths, each translating along a
  smooth bounded path. Every trajectory is a sum of sinusoids, so any time can be evaluated exactly.
  :class:`SceneStatistics` sets the ranges (by default in absolute pixels at any resolution:
  disparities of 0.5-90 px and flows from still and sub-pixel drift to 30+ px per 100 ms).
- Textures are multi-octave periodic value noise plus hard-edged shapes, or crops of natural
  photographs (:mod:`ematch_jax.synth.photos`), one texel of about one pixel at the surface's nominal
  depth, sampled bilinearly (background periodic, objects clamped).

Two renderers describe the same scene: :meth:`Scene.raycast` (any points, float64; used for the
ground truth) and :class:`FrameRenderer` (a whole sensor frame, float32, each planar surface as a
per-frame homography restricted to its bounding box; used by the event simulation).
Everything is vectorised NumPy and deterministic for a given ``numpy.random.Generator``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ematch_jax.synth.texture import pad_texture, sample_texture  # noqa: F401  (also this module's API)

# DSEC's rectified event cameras: f ~ 560 px at 640 px width, baseline ~ 0.6 m.
FOCAL_AT_640 = 560.0
DEFAULT_BASELINE_M = 0.6
BACKGROUND = 0


@dataclass(frozen=True)
class Rig:
    """A rectified stereo pair: pinhole ``(focal, cx, cy)`` shared by both, ``baseline`` metres.

    ``distortion`` is a radial coefficient ``k``: raw pixel ``r`` sees rectified position
    ``c + (r - c) (1 + k |(r - c) / f|^2)`` (the same for both cameras).
    """

    height: int
    width: int
    focal: float
    cx: float
    cy: float
    baseline: float = DEFAULT_BASELINE_M
    distortion: float = 0.0

    @classmethod
    def for_size(cls, height: int, width: int, *, baseline: float = DEFAULT_BASELINE_M,
                 distortion: float = 0.0) -> "Rig":
        """DSEC-like rig scaled to ``(height, width)``: ``f = 560 * width / 640``, centred principal point."""
        return cls(int(height), int(width), FOCAL_AT_640 * width / 640.0,
                   (width - 1) / 2.0, (height - 1) / 2.0, float(baseline), float(distortion))

    @property
    def fb(self) -> float:
        """``focal * baseline`` (pixel metres): disparity = ``fb / depth``."""
        return self.focal * self.baseline

    def rectify_map(self) -> np.ndarray:
        """``(H, W, 2)`` float32: rectified ``(x, y)`` of each raw pixel ``[y, x]``."""
        yr, xr = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        dx, dy = xr - self.cx, yr - self.cy
        g = 1.0 + self.distortion * (dx * dx + dy * dy) / self.focal**2
        return np.stack([self.cx + dx * g, self.cy + dy * g], axis=-1).astype(np.float32)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("height", "width", "focal", "cx", "cy", "baseline", "distortion")}


@dataclass(frozen=True)
class Sinusoids:
    """``p(t) = offset + sum_k amp[k] * sin(omega[k] * t + phase[k])``, ``amp, phase (..., K, 3)``."""

    offset: np.ndarray  # (..., 3)
    amp: np.ndarray  # (..., K, 3)
    omega: np.ndarray  # (..., K, 1) rad/s
    phase: np.ndarray  # (..., K, 3)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """``t (T,)`` seconds -> ``(..., T, 3)``."""
        t = np.asarray(t, np.float64)
        arg = self.omega[..., None, :, :] * t[:, None, None] + self.phase[..., None, :, :]  # (..., T, K, 3)
        return self.offset[..., None, :] + np.sum(self.amp[..., None, :, :] * np.sin(arg), axis=-2)


def rotation_matrices(angles: np.ndarray) -> np.ndarray:
    """``angles (T, 3)`` = (pitch about x, yaw about y, roll about z), rad -> ``R (T, 3, 3)`` = Ry Rx Rz."""
    a, b, c = angles[:, 0], angles[:, 1], angles[:, 2]
    one, zero = np.ones_like(a), np.zeros_like(a)
    rx = np.stack([one, zero, zero, zero, np.cos(a), -np.sin(a), zero, np.sin(a), np.cos(a)], -1).reshape(-1, 3, 3)
    ry = np.stack([np.cos(b), zero, np.sin(b), zero, one, zero, -np.sin(b), zero, np.cos(b)], -1).reshape(-1, 3, 3)
    rz = np.stack([np.cos(c), -np.sin(c), zero, np.sin(c), np.cos(c), zero, zero, zero, one], -1).reshape(-1, 3, 3)
    return ry @ rx @ rz


@dataclass(frozen=True)
class Scene:
    """One synthetic scene (see the module docstring). Surface ``s`` has texture ``textures[s]``."""

    rig: Rig
    cam_pos: Sinusoids  # (3,) offsets
    cam_rot: Sinusoids
    bg_point: np.ndarray  # (3,) a point of the background plane
    bg_normal: np.ndarray  # (3,) unit normal, towards the camera's forward direction
    bg_e1: np.ndarray  # (3,) in-plane basis (texture u)
    bg_e2: np.ndarray  # (3,) in-plane basis (texture v)
    obj_motion: Sinusoids  # (J, 3) offsets: centre of object j; its plane is z = centre_z
    obj_half: np.ndarray  # (J, 2) half extents in metres (x, y)
    obj_ellipse: np.ndarray  # (J,) bool
    textures: tuple  # (S,) of padded (h + 1, w + 1) float32 intensities in (0, 1], see pad_texture
    texel: np.ndarray  # (S,) metres per texel

    @property
    def num_objects(self) -> int:
        return int(self.obj_half.shape[0])

    # ----------------------------------------------------------------------------------- poses
    def camera_pose(self, t: np.ndarray, camera: str = "left") -> tuple[np.ndarray, np.ndarray]:
        """``t (T,)`` seconds -> centre ``C (T, 3)`` and rotation ``R (T, 3, 3)`` of ``camera``."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        c = self.cam_pos(t)
        r = rotation_matrices(self.cam_rot(t))
        if camera == "right":
            c = c + r[:, :, 0] * self.rig.baseline
        elif camera != "left":
            raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")
        return c, r

    # ----------------------------------------------------------------------------------- rays
    def raycast(self, x: np.ndarray, y: np.ndarray, t: np.ndarray, camera: str = "left",
                dtype=np.float64) -> dict[str, np.ndarray]:
        """Visible surface of rectified pixels ``x, y (P,)`` at times ``t (T,)`` seconds.

        Returns ``(T, P)`` arrays: ``sid`` (int, -1 = nothing), ``depth`` (camera z, metres), texture
        coordinates ``tu, tv`` (texels) and the world point ``X (T, P, 3)``.
        """
        rig = self.rig
        x = np.asarray(x, dtype).ravel()
        y = np.asarray(y, dtype).ravel()
        c, r = self.camera_pose(t, camera)
        c, r = c.astype(dtype), r.astype(dtype)
        dcx = (x - dtype(rig.cx)) / dtype(rig.focal)
        dcy = (y - dtype(rig.cy)) / dtype(rig.focal)
        # world direction of each ray (camera z component is 1, so the ray parameter is the depth)
        d = [r[:, i, 0, None] * dcx + r[:, i, 1, None] * dcy + r[:, i, 2, None] for i in range(3)]
        cx_, cy_, cz_ = (c[:, i, None] for i in range(3))

        n = self.bg_normal.astype(dtype)
        denom = n[0] * d[0] + n[1] * d[1] + n[2] * d[2]
        num = (n @ self.bg_point).astype(dtype) - (c @ n)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(denom > 1e-6, num / denom, np.inf).astype(dtype)
        depth = np.where(depth > 0, depth, np.inf)
        sid = np.where(np.isfinite(depth), BACKGROUND, -1).astype(np.int32)
        lu = np.zeros_like(depth)
        lv = np.zeros_like(depth)

        t1 = np.atleast_1d(np.asarray(t, np.float64))
        centres = self.obj_motion(t1).astype(dtype) if self.num_objects else None  # (J, T, 3)
        for j in range(self.num_objects):
            oc = centres[j]
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (oc[:, 2, None] - cz_) / d[2]
            px = cx_ + s * d[0] - oc[:, 0, None]
            py = cy_ + s * d[1] - oc[:, 1, None]
            hx, hy = dtype(self.obj_half[j, 0]), dtype(self.obj_half[j, 1])
            if self.obj_ellipse[j]:
                inside = (px / hx) ** 2 + (py / hy) ** 2 <= 1
            else:
                inside = (np.abs(px) <= hx) & (np.abs(py) <= hy)
            hit = inside & (s > 0) & (s < depth)
            depth = np.where(hit, s, depth)
            sid = np.where(hit, j + 1, sid)
            lu = np.where(hit, px + hx, lu)
            lv = np.where(hit, py + hy, lv)

        world = [cx_ + depth * d[0], cy_ + depth * d[1], cz_ + depth * d[2]]
        is_bg = sid == BACKGROUND
        if np.any(is_bg):
            with np.errstate(invalid="ignore"):  # rays that miss everything: inf * 0 (masked by sid)
                rel = [world[i] - dtype(self.bg_point[i]) for i in range(3)]
                bu = sum(rel[i] * dtype(self.bg_e1[i]) for i in range(3))
                bv = sum(rel[i] * dtype(self.bg_e2[i]) for i in range(3))
            lu = np.where(is_bg, bu, lu)
            lv = np.where(is_bg, bv, lv)
        texel = self.texel.astype(dtype)[np.maximum(sid, 0)]
        return {
            "sid": sid,
            "depth": np.where(sid >= 0, depth, np.inf),
            "tu": lu / texel,
            "tv": lv / texel,
            "X": np.stack(world, axis=-1),
        }

    def intensity(self, hit: dict[str, np.ndarray]) -> np.ndarray:
        """Bilinear texture lookup of a :meth:`raycast` result -> intensity ``(T, P)`` in (0, 1]."""
        sid = hit["sid"]
        out = np.full(sid.shape, 0.5, np.float32)
        for s in range(len(self.textures)):
            m = sid == s
            if np.any(m):
                out[m] = sample_texture(self.textures[s], hit["tu"][m], hit["tv"][m], wrap=s == BACKGROUND)
        return out

    def log_intensity(self, x: np.ndarray, y: np.ndarray, t: np.ndarray, camera: str = "left") -> np.ndarray:
        """Log intensity ``(T, P)`` float32 seen by rectified pixels ``x, y (P,)`` at times ``t (T,)`` s."""
        return np.log(self.intensity(self.raycast(x, y, t, camera, dtype=np.float32)))

    # ----------------------------------------------------------------------------------- truth
    def flow(self, t_from: float, t_to: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact forward flow of the left camera: ``(H, W, 2)`` float64 and ``visible (H, W)`` bool.

        Pixel ``(x, y)`` at ``t_from`` (seconds) moves to ``(x + u, y + v)`` at ``t_to``. ``visible`` is
        False where the surface point leaves the frame, goes behind the camera or is occluded.
        """
        H, W = self.rig.height, self.rig.width
        y, x = np.mgrid[0:H, 0:W].astype(np.float64)
        x, y = x.ravel(), y.ravel()
        fwd, ok = self.flow_at(x, y, t_from, t_to)
        return fwd.reshape(H, W, 2), ok.reshape(H, W)

    def flow_at(self, x: np.ndarray, y: np.ndarray, t_from: float, t_to: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`flow` at arbitrary rectified pixels ``x, y (P,)`` -> ``(P, 2)``, ``(P,)``."""
        rig = self.rig
        hit = self.raycast(x, y, np.array([t_from]))
        sid = hit["sid"][0]
        X = hit["X"][0]
        if self.num_objects:
            shift = self.obj_motion(np.array([t_to]))[:, 0] - self.obj_motion(np.array([t_from]))[:, 0]  # (J, 3)
            shift = np.concatenate([np.zeros((1, 3)), shift], axis=0)
            X = X + shift[np.maximum(sid, 0)]
        c, r = self.camera_pose(np.array([t_to]))
        with np.errstate(invalid="ignore"):  # points of rays that hit nothing are inf (not ok below)
            Xc = (X - c[0]) @ r[0]  # R^T (X - C)
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x1 = rig.focal * Xc[:, 0] / z + rig.cx
            y1 = rig.focal * Xc[:, 1] / z + rig.cy
        ok = (sid >= 0) & (z > 1e-3) & np.isfinite(x1) & np.isfinite(y1)
        x1 = np.where(ok, x1, x)
        y1 = np.where(ok, y1, y)
        ok &= (x1 >= 0) & (x1 <= rig.width - 1) & (y1 >= 0) & (y1 <= rig.height - 1)
        hit1 = self.raycast(x1, y1, np.array([t_to]))
        with np.errstate(invalid="ignore"):  # inf - inf where neither ray hits anything (not ok already)
            ok &= (hit1["sid"][0] == sid) & (np.abs(hit1["depth"][0] - z) <= 1e-4 * np.abs(z) + 1e-6)
        flow = np.stack([x1 - x, y1 - y], axis=-1)
        return np.where(ok[:, None], flow, 0.0), ok

    def disparity(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact disparity in the rectified left view at ``t`` s: ``(H, W)`` float64 and ``visible (H, W)``.

        ``d = f b / Z``; ``visible`` is False where the point is outside or occluded in the right view.
        """
        rig = self.rig
        H, W = rig.height, rig.width
        y, x = np.mgrid[0:H, 0:W].astype(np.float64)
        x, y = x.ravel(), y.ravel()
        hit = self.raycast(x, y, np.array([t]))
        sid, depth = hit["sid"][0], hit["depth"][0]
        ok = (sid >= 0) & np.isfinite(depth) & (depth > 1e-3)
        d = np.where(ok, rig.fb / np.where(ok, depth, 1.0), 0.0)
        xr = x - d
        ok &= xr >= 0
        hit_r = self.raycast(np.where(ok, xr, x), y, np.array([t]), camera="right")
        with np.errstate(invalid="ignore"):  # inf - inf where nothing is hit (not ok anyway)
            ok &= (hit_r["sid"][0] == sid) & (np.abs(hit_r["depth"][0] - depth) <= 1e-4 * depth + 1e-6)
        return np.where(ok, d, 0.0).reshape(H, W), ok.reshape(H, W)

    def max_image_speed(self, duration_s: float, samples: int = 24) -> float:
        """Upper estimate of the left image speed (px/s) over ``[0, duration_s]`` on a coarse grid."""
        rig = self.rig
        ys, xs = np.meshgrid(np.linspace(0, rig.height - 1, 12), np.linspace(0, rig.width - 1, 16), indexing="ij")
        dt = 2e-3
        best = 0.0
        for t in np.linspace(0, max(duration_s - dt, 0), samples):
            f, ok = self.flow_at(xs.ravel(), ys.ravel(), t, t + dt)
            if np.any(ok):
                best = max(best, float(np.max(np.hypot(f[ok, 0], f[ok, 1]))) / dt)
        return best


class FrameRenderer:
    """Whole-frame renderer of one camera of a :class:`Scene`, at the raw sensor pixels.

    Each planar surface maps pixels to texels by a homography and has an inverse depth affine in
    the normalised ray, so a frame costs a few passes over the image (objects only over their
    projected bounding box). Frames are rendered in batches to amortise NumPy's per-call cost.
    Agrees with :meth:`Scene.raycast` + :meth:`Scene.intensity` (float32 rounding aside).
    """

    def __init__(self, scene: Scene, camera: str = "left", batch_elems: int = 400_000):
        rig = scene.rig
        self.scene, self.camera = scene, camera
        rect = rig.rectify_map().astype(np.float64)
        self.dcx = ((rect[..., 0] - rig.cx) / rig.focal).astype(np.float32)  # (H, W)
        self.dcy = ((rect[..., 1] - rig.cy) / rig.focal).astype(np.float32)
        yr, xr = np.mgrid[0:rig.height, 0:rig.width]
        self.margin = int(np.ceil(max(np.abs(rect[..., 0] - xr).max(), np.abs(rect[..., 1] - yr).max()))) + 2
        self.batch = max(1, batch_elems // (rig.height * rig.width))

    def __call__(self, times_us: np.ndarray) -> np.ndarray:
        """``times_us (F,)`` microseconds -> log intensity ``(F, H * W)`` float32 (raw pixel order)."""
        t = np.atleast_1d(np.asarray(times_us, np.float64)) * 1e-6
        out = [np.log(self.frames(t[i:i + self.batch])) for i in range(0, t.size, self.batch)]
        return np.concatenate(out).reshape(t.size, -1)

    def frame(self, t: float) -> np.ndarray:
        """Intensity ``(H, W)`` float32 of the raw sensor at ``t`` seconds (0.5 where nothing is hit)."""
        return self.frames(np.array([t]))[0]

    def _plane(self, c, r, point, normal, e1, e2, texel, win):
        """Inverse depth and texel coordinates ``(F, h, w)`` of a plane over raw window ``win``
        for camera centres ``c (F, 3)`` and rotations ``r (F, 3, 3)``."""
        dcx, dcy = self.dcx[win][None], self.dcy[win][None]
        den = (point - c) @ normal  # (F,)
        front = den > 1e-9
        den = np.where(front, den, 1.0)
        rt = np.swapaxes(r, 1, 2)  # camera <- world
        m = (rt @ normal) / den[:, None]
        k1 = (rt @ e1) / texel
        k2 = (rt @ e2) / texel
        a1 = ((c - point) @ e1) / texel
        a2 = ((c - point) @ e2) / texel

        def col(v):
            return v.astype(np.float32)[:, None, None]

        invs = col(m[:, 0]) * dcx + col(m[:, 1]) * dcy + col(m[:, 2])
        ok = (invs > 0) & col(front.astype(np.float32)).astype(bool)
        s = 1.0 / np.where(ok, invs, np.float32(1))
        tu = col(a1) + (col(k1[:, 0]) * dcx + col(k1[:, 1]) * dcy + col(k1[:, 2])) * s
        tv = col(a2) + (col(k2[:, 0]) * dcx + col(k2[:, 1]) * dcy + col(k2[:, 2])) * s
        return np.where(ok, invs, np.float32(0)), tu, tv

    def frames(self, t: np.ndarray) -> np.ndarray:
        """Intensity ``(F, H, W)`` float32 of the raw sensor at times ``t (F,)`` seconds."""
        sc, rig = self.scene, self.scene.rig
        t = np.atleast_1d(np.asarray(t, np.float64))
        c, r = sc.camera_pose(t, self.camera)
        full = (slice(None), slice(None))
        shape = (t.size, rig.height, rig.width)
        invz, tu, tv = self._plane(c, r, sc.bg_point, sc.bg_normal, sc.bg_e1, sc.bg_e2, sc.texel[0], full)
        image = np.where(invz > 0, sample_texture(sc.textures[0], tu, tv, wrap=True), np.float32(0.5))
        image = np.broadcast_to(image, shape).copy()
        if not sc.num_objects:
            return image
        centres = sc.obj_motion(t)  # (J, F, 3)
        ex, ey, ez = np.eye(3)
        signs = np.array([[sx, sy, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
        for j in range(sc.num_objects):
            o = centres[j]  # (F, 3)
            hx, hy = sc.obj_half[j]
            corners = o[:, None, :] + signs * np.array([hx, hy, 0.0])  # (F, 4, 3)
            xc = np.einsum("fki,fij->fkj", corners - c[:, None, :], r)  # camera coordinates
            if np.all(xc[..., 2] <= 0):
                continue
            if np.any(xc[..., 2] <= 1e-3):
                win = full
            else:
                px = rig.focal * xc[..., 0] / xc[..., 2] + rig.cx
                py = rig.focal * xc[..., 1] / xc[..., 2] + rig.cy
                x0 = max(int(np.floor(px.min())) - self.margin, 0)
                x1 = min(int(np.ceil(px.max())) + self.margin + 1, rig.width)
                y0 = max(int(np.floor(py.min())) - self.margin, 0)
                y1 = min(int(np.ceil(py.max())) + self.margin + 1, rig.height)
                if x0 >= x1 or y0 >= y1:
                    continue
                win = (slice(y0, y1), slice(x0, x1))
            tx = sc.texel[j + 1]
            corner = o - ex * hx - ey * hy
            invs, tu, tv = self._plane(c, r, corner, ez, ex, ey, tx, win)
            lx = tu * np.float32(tx / hx) - 1  # in [-1, 1] inside
            ly = tv * np.float32(tx / hy) - 1
            if sc.obj_ellipse[j]:
                inside = lx * lx + ly * ly <= 1
            else:
                inside = (np.abs(lx) <= 1) & (np.abs(ly) <= 1)
            wz = invz[(slice(None),) + win] if invz.shape[0] == t.size else np.broadcast_to(invz, shape)[(slice(None),) + win]
            hit = inside & (invs > wz)
            if np.any(hit):
                if invz.shape[0] != t.size:
                    invz = np.broadcast_to(invz, shape).copy()
                sl = (slice(None),) + win
                image[sl] = np.where(hit, sample_texture(sc.textures[j + 1], tu, tv, wrap=False), image[sl])
                invz[sl] = np.where(hit, invs, invz[sl])
        return image


# --------------------------------------------------------------------------------- textures
def _value_noise(rng: np.random.Generator, h: int, w: int, spacing: int) -> np.ndarray:
    """Periodic smooth value noise ``(h, w)`` with grid ``spacing`` (divides h and w)."""
    gh, gw = max(h // spacing, 1), max(w // spacing, 1)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    yy = (np.arange(h) + 0.5) / h * gh - 0.5
    xx = (np.arange(w) + 0.5) / w * gw - 0.5
    y0, x0 = np.floor(yy).astype(int), np.floor(xx).astype(int)
    fy, fx = (yy - y0).astype(np.float32), (xx - x0).astype(np.float32)
    fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)  # smoothstep
    ya, yb = y0 % gh, (y0 + 1) % gh
    xa, xb = x0 % gw, (x0 + 1) % gw
    top = g[ya][:, xa] * (1 - fx) + g[ya][:, xb] * fx
    bot = g[yb][:, xa] * (1 - fx) + g[yb][:, xb] * fx
    return top * (1 - fy)[:, None] + bot * fy[:, None]


def make_texture(rng: np.random.Generator, h: int, w: int, *, periodic: bool) -> np.ndarray:
    """Texture ``(h, w)`` float32 in [0.03, 1]: value noise at spacings 2..64 texels plus hard-edged
    discs and rectangles (edges for events, several scales for matching). ``periodic`` wraps shapes too."""
    noise = np.zeros((h, w), np.float32)
    for spacing, weight in ((2, 0.6), (4, 0.8), (8, 1.0), (16, 1.0), (32, 0.9), (64, 0.8)):
        noise += weight * _value_noise(rng, h, w, spacing)
    noise = (noise - noise.mean()) / (noise.std() + 1e-6)
    tex = 0.5 + 0.22 * noise
    n_shapes = int(rng.integers(h * w // 2500 + 2, h * w // 900 + 4))
    rmax = min(0.18 * min(h, w) + 3, 40.0)
    for _ in range(n_shapes):
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        ry, rx = rng.uniform(1.5, rmax), rng.uniform(1.5, rmax)
        ellipse = rng.random() < 0.5
        level = rng.uniform(0.05, 0.95)
        # paint inside the bounding box only (rows / columns taken modulo the size when periodic)
        rows = np.arange(int(np.floor(cy - ry)), int(np.ceil(cy + ry)) + 1)
        cols = np.arange(int(np.floor(cx - rx)), int(np.ceil(cx + rx)) + 1)
        dy, dx = (rows - cy)[:, None], (cols - cx)[None, :]
        if periodic:
            rows, cols = rows % h, cols % w
        keep_r = (rows >= 0) & (rows < h)
        keep_c = (cols >= 0) & (cols < w)
        rows, cols, dy, dx = rows[keep_r], cols[keep_c], dy[keep_r], dx[:, keep_c]
        if ellipse:
            inside = (dy / ry) ** 2 + (dx / rx) ** 2 <= 1
        else:
            inside = (np.abs(dy) <= ry) & (np.abs(dx) <= rx)
        block = tex[np.ix_(rows, cols)]
        tex[np.ix_(rows, cols)] = np.where(inside, 0.7 * level + 0.3 * block, block)
    return np.clip(tex, 0.03, 1.0).astype(np.float32)


# --------------------------------------------------------------------------------- scenes
def _sinusoids(rng: np.random.Generator, offset: np.ndarray, vmax: np.ndarray, k: int,
               period: tuple[float, float]) -> Sinusoids:
    """Random sum of ``k`` sinusoids per axis starting at ``offset`` whose speed stays below ``vmax``."""
    lead = offset.shape[:-1]
    omega = 2 * np.pi / rng.uniform(*period, lead + (k, 1))
    amp = rng.uniform(0.3, 1.0, lead + (k, 3)) * np.asarray(vmax)[..., None, :] / (k * omega)
    amp *= rng.choice([-1.0, 1.0], lead + (k, 3))
    phase = rng.uniform(0, 2 * np.pi, lead + (k, 3))
    offset = offset - np.sum(amp * np.sin(phase), axis=-2)  # so that p(0) = offset
    return Sinusoids(offset, amp, omega, phase)


@dataclass(frozen=True)
class SceneStatistics:
    """What :func:`random_scene` draws. Pixel figures are per 100 ms and, by default, *absolute*: the same
    disparities and image motions at every resolution (a camera pair of any size can have any baseline, and
    crops of DSEC keep its 0-90 px). ``scale_with_rig=True`` states them at DSEC's 640 px width instead and
    scales them with the rig's focal length (DSEC's geometry at another size; what version 2 drew).

    Distribution (defaults): object disparities log-uniform in ``object_disparity`` (2-90 px: 30 % of
    objects above 30 px), the background plane's log-uniform in ``background_disparity``
    (0.5-20 px); flow from objects moving on their own (at most ``object_speed``) over a moving, turning
    camera. A scene's motion is slowed with probability ``slow_fraction`` by a factor log-uniform in
    ``motion_scale`` (sub-pixel drift to a few px per 100 ms), and its camera is still with probability
    ``still_fraction`` (only the objects move); the others keep DSEC's full motion (30+ px per 100 ms).

    ``textures``: ``"procedural"`` (value noise and shapes), ``"photos"`` (crops of
    :data:`~ematch_jax.synth.photos.TRAIN_PHOTOS`), ``"mixed"`` (each surface a photo with probability
    ``photo_fraction``) or ``"heldout"`` (only :data:`~ematch_jax.synth.photos.HELDOUT_PHOTOS`).
    """

    object_disparity: tuple[float, float] = (2.0, 90.0)  # px, log-uniform per object (sets its depth)
    background_disparity: tuple[float, float] = (0.5, 20.0)  # px at the background plane's centre
    objects: tuple[int, int] = (3, 7)  # number of moving objects, [low, high)
    object_speed: float = 30.0  # px per 100 ms: upper bound of an object's own lateral image speed
    camera_speed: tuple[float, float, float] = (1.5, 0.5, 2.0)  # m/s along x, y, z (forward)
    camera_turn: tuple[float, float, float] = (0.15, 0.45, 0.1)  # rad/s pitch, yaw, roll at f = 560 px (0.45: 25 px)
    textures: str = "mixed"
    photo_fraction: float = 0.6
    scale_with_rig: bool = False  # True: the pixel figures above are at 640 px width, scaled with the focal length
    slow_fraction: float = 0.35  # probability that a scene's motion is slowed by a factor drawn from motion_scale
    motion_scale: tuple[float, float] = (0.02, 0.5)  # log-uniform slow-down of a slowed scene's speeds
    still_fraction: float = 0.1  # probability that the camera does not move (objects still do)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


DSEC_STATISTICS = SceneStatistics()
#: what synth version 2 drew: DSEC's ranges at 640 px scaled with the rig, every scene at full motion (the
#: scenes are the same, draw for draw, as version 2's; the old held-out benchmark)
RIG_SCALED_V2_STATISTICS = SceneStatistics(object_disparity=(8.0, 90.0), background_disparity=(2.0, 16.0),
                                           scale_with_rig=True, slow_fraction=0.0, still_fraction=0.0)


def _scaled(s: Sinusoids, factor: float) -> Sinusoids:
    """``s`` with every speed multiplied by ``factor`` and the same position at ``t = 0``."""
    p0 = s.offset + np.sum(s.amp * np.sin(s.phase), axis=-2)
    amp = s.amp * factor
    return Sinusoids(p0 - np.sum(amp * np.sin(s.phase), axis=-2), amp, s.omega, s.phase)


def _surface_texture(rng: np.random.Generator, h: int, w: int, *, periodic: bool,
                     stats: SceneStatistics) -> np.ndarray:
    from ematch_jax.synth.photos import HELDOUT_PHOTOS, TEXTURE_SETS, TRAIN_PHOTOS, photo_texture

    kind = stats.textures
    if kind not in TEXTURE_SETS:
        raise ValueError(f"textures must be one of {TEXTURE_SETS}, got {kind!r}")
    if kind == "heldout":
        return photo_texture(rng, h, w, HELDOUT_PHOTOS)
    if kind == "photos" or (kind == "mixed" and rng.random() < stats.photo_fraction):
        return photo_texture(rng, h, w, TRAIN_PHOTOS)
    return make_texture(rng, h, w, periodic=periodic)


def random_scene(rng: np.random.Generator, rig: Rig, stats: SceneStatistics = DSEC_STATISTICS) -> Scene:
    """A random scene for ``rig`` with the ranges of ``stats`` (see :class:`SceneStatistics`)."""
    f = rig.focal
    # the focal length the pixel figures are stated at: 560 px at 640 px width scaled with the rig (depths are
    # then the same at any resolution), or the rig's own (the figures are absolute pixels)
    f_ref = FOCAL_AT_640 if stats.scale_with_rig else f
    fb_ref = f_ref * rig.baseline
    # camera: bounded smooth motion (forward and lateral), turning mostly about the vertical axis (turn rates
    # are stated at f = 560 px: the same image speed in absolute pixels at any focal length). Absolute
    # disparities put objects nearer a short-focal rig, so its forward speed shrinks with f (the same travel
    # relative to depth, no driving through objects); lateral speeds give the same pixels at any f
    turn = np.array(stats.camera_turn) * (1.0 if stats.scale_with_rig else FOCAL_AT_640 / f)
    speed = np.array(stats.camera_speed) * ([1.0, 1.0, 1.0] if stats.scale_with_rig else [1.0, 1.0, f / FOCAL_AT_640])
    cam_pos = _sinusoids(rng, np.zeros(3), speed, 2, (3.0, 8.0))
    cam_rot = _sinusoids(rng, np.zeros(3), turn, 2, (3.0, 8.0))

    # background: far plane, tilted by up to ~15 degrees
    z_bg = fb_ref / float(np.exp(rng.uniform(*np.log(stats.background_disparity))))
    tilt = rotation_matrices(np.array([[rng.uniform(-0.26, 0.26), rng.uniform(-0.26, 0.26), 0.0]]))[0]
    normal = tilt @ np.array([0.0, 0.0, 1.0])
    e1, e2 = tilt @ np.array([1.0, 0.0, 0.0]), tilt @ np.array([0.0, 1.0, 0.0])
    bg_point = np.array([0.0, 0.0, z_bg])

    # objects: fronto-parallel, depths log-uniform in disparity, each moving at most object_speed px/100 ms
    n_obj = int(rng.integers(*stats.objects))
    z_obj = fb_ref / np.exp(rng.uniform(*np.log(stats.object_disparity), n_obj))
    half_px = rng.uniform(0.07, 0.2, n_obj) * rig.width
    aspect = rng.uniform(0.5, 1.6, n_obj)
    half = np.stack([half_px * z_obj / f, half_px * aspect * z_obj / f], axis=-1)
    u0 = rng.uniform(0.1, 0.9, n_obj) * rig.width
    v0 = rng.uniform(0.15, 0.85, n_obj) * rig.height
    centre0 = np.stack([(u0 - rig.cx) * z_obj / f, (v0 - rig.cy) * z_obj / f, z_obj], axis=-1)
    v_lat = stats.object_speed / 0.1 * z_obj / f_ref  # m/s giving object_speed px per 100 ms (at f_ref)
    vmax = np.stack([v_lat, v_lat / 3, 0.05 * z_obj], axis=-1)
    obj_motion = _sinusoids(rng, centre0, vmax, 2, (4.0, 10.0))
    ellipse = rng.random(n_obj) < 0.4

    # textures: ~1 texel per pixel at each surface's nominal depth
    texel = np.concatenate([[z_bg / f], z_obj / f])
    bg_h = int(np.ceil((1.8 * rig.height + 96) / 64) * 64)
    bg_w = int(np.ceil((1.8 * rig.width + 96) / 64) * 64)
    shapes = [(bg_h, bg_w)] + [(int(np.ceil(2 * hy / tx)) + 2, int(np.ceil(2 * hx / tx)) + 2)
                               for (hx, hy), tx in zip(half, texel[1:])]
    textures = []
    for s, (h, w) in enumerate(shapes):
        tex = _surface_texture(rng, h, w, periodic=s == 0, stats=stats)
        if s > 0:  # each object has its own brightness and contrast
            tex = np.clip(rng.uniform(0.6, 1.4) * (tex - 0.5) + rng.uniform(0.3, 0.7), 0.03, 1.0)
        textures.append(tex.astype(np.float32))
    # slow and still scenes (drawn last, so that without them the scene is version 2's draw for draw)
    if stats.slow_fraction > 0 and rng.random() < stats.slow_fraction:
        factor = float(np.exp(rng.uniform(*np.log(stats.motion_scale))))
        cam_pos, cam_rot, obj_motion = (_scaled(m, factor) for m in (cam_pos, cam_rot, obj_motion))
    if stats.still_fraction > 0 and rng.random() < stats.still_fraction:
        cam_pos, cam_rot = _scaled(cam_pos, 0.0), _scaled(cam_rot, 0.0)
    # (the background texture is centred on the initial view; it wraps anyway)
    return Scene(
        rig=rig, cam_pos=cam_pos, cam_rot=cam_rot,
        bg_point=bg_point - e1 * (bg_w / 2) * texel[0] - e2 * (bg_h / 2) * texel[0],
        bg_normal=normal, bg_e1=e1, bg_e2=e2, obj_motion=obj_motion, obj_half=half, obj_ellipse=ellipse,
        textures=tuple(pad_texture(t, wrap=i == BACKGROUND) for i, t in enumerate(textures)),
        texel=texel.astype(np.float64),
    )
