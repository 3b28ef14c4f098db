"""Synthetic stereo world with exact ground truth: scenes, trajectories, a ray-casting renderer.

Axes follow REP-103. The **world** frame (published as ``odom``) is x forward, y left, z up, with
the ground at z = 0; every trajectory starts at world x = y = 0 heading +x. The **camera optical**
frame is z forward, x right, y down. The body frame that moves along a trajectory is x forward,
y left, z up; ``T_BODY_CAM`` rotates it into the optical frame. ``T_world_cam`` maps points of the
left optical frame into the world; the right camera sits at +baseline along the left optical x
(optionally turned by a small ``right_rotation_deg`` that the camera_info does not tell: a
mis-rectified rig).

Scenes (``SCENES``) are textured rectangles: planes (floors, ceilings, ground) and the outward
faces of boxes (walls, buildings, crates), all laid out around one path layout: a straight run
along +x, and a rounded rectangle (loop) that turns left at ``loop_x1`` and ``loop_y1``.
Textures are procedural (multi-octave value noise plus sharp shapes, periodic tiles) in one
mip-mapped atlas sampled trilinearly, so the right image warped by the ground-truth disparity
reproduces the left one to within about a grey level.

Rendering casts one ray per pixel centre (pixel (u, v) at image coordinates u, v, OpenCV
convention) against every surface, vectorised with numpy per surface over the screen bounding
box of its near-clipped outline, keeps the nearest hit (z-buffer), then samples the atlas with
``cv2.remap``. Depth is the optical-axis depth z in metres; disparity is
``fx * baseline_m / depth_m`` computed in float32; both NaN where a ray hits nothing (sky).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Sequence
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from mvg_ros.core.camera import R_BODY_OPTICAL, StereoCameraModel
from mvg_ros.errors import SynthError

__all__ = [
    'SCENES',
    'TRAJECTORIES',
    'ENCODINGS',
    'STAMP0_NS',
    'T_BODY_CAM',
    'Surface',
    'Scene',
    'make_scene',
    'Trajectory',
    'make_trajectory',
    'StereoFrame',
    'Renderer',
    'SynthConfig',
    'Sequence_',
    'make_sequence',
]

FloatArray = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]

SCENES = ('corridor', 'street', 'yard')
TRAJECTORIES = ('straight', 'turn', 'loop', 'handheld')
ENCODINGS = ('mono8', 'bgr8')
STAMP0_NS = 1_700_000_000_000_000_000  # stamp of frame 0 (2023-11-14T22:13:20Z), fixed for determinism

# Optical axes expressed in the body (x fwd, y left, z up): x_opt = -y, y_opt = -z, z_opt = x.
T_BODY_CAM = np.eye(4)
T_BODY_CAM[:3, :3] = R_BODY_OPTICAL

_TILE = 512  # texels per texture tile side (periodic)
_GUTTER = 64  # wrap-around border of each tile in the atlas (keeps bilinear taps inside up to level 6)
_LEVELS = 8  # mip levels 0..7
_NEAR_M = 0.05  # rays hit nothing nearer than this depth
_FAR_M = 1e18  # depth buffer value of rays that hit nothing (finite: keeps the footprint maths NaN-free)
_FLAT_GREY = 150.0  # grey of the flat (textureless) tile; the sky samples it too


# --------------------------------------------------------------------------------------------
# Scenes


@dataclasses.dataclass(frozen=True, eq=False)
class Surface:
    """One single-sided textured rectangle in the world (metres, world frame).

    Points are ``origin + s * axis_s + t * axis_t`` for 0 <= s <= size_s_m, 0 <= t <= size_t_m;
    it is visible from the side of ``normal = axis_s x axis_t``. Texture coordinates are
    ``(s, t) / texel_m + offset`` texels into atlas tile ``tile`` (periodic).
    """

    origin: FloatArray
    axis_s: FloatArray
    axis_t: FloatArray
    size_s_m: float
    size_t_m: float
    texel_m: float
    tile: int
    shade: float
    tint_bgr: tuple[float, float, float]
    offset_texels: tuple[float, float]

    @property
    def normal(self) -> FloatArray:
        """Unit normal of the visible side (world frame)."""
        return np.cross(self.axis_s, self.axis_t)

    def corners(self) -> FloatArray:
        """(4, 3) world corners in order (0,0), (s,0), (s,t), (0,t)."""
        s = self.axis_s * self.size_s_m
        t = self.axis_t * self.size_t_m
        return np.stack([self.origin, self.origin + s, self.origin + s + t, self.origin + t])


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A named world: surfaces, the texture atlas and the path layout trajectories follow (metres)."""

    name: str
    surfaces: tuple[Surface, ...]
    atlas: U8  # stacked mip levels of the tile atlas, grey levels
    atlas_tiles: tuple[int, int]  # tiles per row, rows
    atlas_level_y: tuple[int, ...]  # first row of each mip level in ``atlas``
    camera_height_m: float
    speed_mps: float
    loop_x0: float
    loop_x1: float
    loop_y1: float
    corner_radius_m: float
    straight_end_m: float  # the straight run is free up to this x
    sky_grey: float
    sky_bgr: tuple[float, float, float]


def _vec(x: float, y: float, z: float) -> FloatArray:
    return np.array([x, y, z], dtype=np.float64)


class _Builder:
    """Collects surfaces of a scene with random texture choice, shading and tint."""

    sun = _vec(0.4, 0.3, 0.866) / np.linalg.norm([0.4, 0.3, 0.866])

    def __init__(self, rng: np.random.Generator, n_tiles: int, textureless: float) -> None:
        self.rng = rng
        self.n_tiles = n_tiles
        self.textureless = textureless
        self.surfaces: list[Surface] = []

    def rect(
        self,
        origin: FloatArray,
        axis_s: FloatArray,
        axis_t: FloatArray,
        size_s: float,
        size_t: float,
        texel_m: float,
        tint: tuple[float, float, float] | None = None,
    ) -> None:
        if size_s <= 0 or size_t <= 0:
            return
        rng = self.rng
        textured_tiles = self.n_tiles - 1  # the last tile is flat (textureless)
        flat = self.textureless > 0 and rng.random() < self.textureless
        tile = textured_tiles if flat else int(rng.integers(textured_tiles))
        normal = np.cross(axis_s, axis_t)
        shade = 0.62 + 0.38 * max(0.0, float(normal @ self.sun))
        if tint is None:
            base = rng.uniform(0.7, 1.0, size=3)
            tint = (float(base[0]), float(base[1]), float(base[2]))
        offset = (float(rng.uniform(0, _TILE)), float(rng.uniform(0, _TILE)))
        self.surfaces.append(
            Surface(origin, axis_s, axis_t, float(size_s), float(size_t), texel_m, tile, shade, tint, offset)
        )

    def box(
        self,
        x0: float,
        x1: float,
        y0: float,
        y1: float,
        z0: float,
        z1: float,
        texel_m: float,
        yaw: float = 0.0,
    ) -> None:
        """Outward faces of a box (bottom face omitted when it rests on the ground); yaw about +z."""
        c, s = math.cos(yaw), math.sin(yaw)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        ex, ey = _vec(c, s, 0.0), _vec(-s, c, 0.0)
        up = _vec(0.0, 0.0, 1.0)
        hx, hy = (x1 - x0) / 2, (y1 - y0) / 2
        centre = _vec(cx, cy, 0.0)

        def p(a: float, b: float, z: float) -> FloatArray:
            return centre + a * ex + b * ey + z * up

        w, d, h = x1 - x0, y1 - y0, z1 - z0
        self.rect(p(hx, -hy, z0), ey, up, d, h, texel_m)  # +x face
        self.rect(p(-hx, hy, z0), -ey, up, d, h, texel_m)  # -x face
        self.rect(p(hx, hy, z0), -ex, up, w, h, texel_m)  # +y face
        self.rect(p(-hx, -hy, z0), ex, up, w, h, texel_m)  # -y face
        self.rect(p(-hx, -hy, z1), ex, ey, w, d, texel_m)  # top
        if z0 > 0:
            self.rect(p(-hx, hy, z0), ex, -ey, w, d, texel_m)  # bottom


def _value_noise(rng: np.random.Generator, cell: int) -> F32:
    """Periodic (tileable) smooth noise of one octave: unit-variance grid every ``cell`` texels.

    Catmull-Rom interpolation written with element-wise numpy operations only, which round the
    same way on every CPU (the sample bags are regenerated byte for byte).
    """
    g = _TILE // cell
    grid = rng.standard_normal((g, g)).astype(np.float32)
    x = (np.arange(_TILE) + 0.5) / cell - 0.5  # source coordinate of each output texel
    i = np.floor(x).astype(np.intp)
    f = x - i
    f2 = f * f
    f3 = f2 * f
    weights = np.stack(
        [(-f3 + 2 * f2 - f) / 2, (3 * f3 - 5 * f2 + 2) / 2, (-3 * f3 + 4 * f2 + f) / 2, (f3 - f2) / 2], axis=1
    ).astype(np.float32)
    index = (i[:, None] + np.arange(-1, 3)[None, :]) % g
    rows = np.zeros((g, _TILE), np.float32)
    for k in range(4):
        rows += weights[None, :, k] * grid[:, index[:, k]]
    out = np.zeros((_TILE, _TILE), np.float32)
    for k in range(4):
        out += weights[:, k, None] * rows[index[:, k], :]
    return out


def _texture_tile(rng: np.random.Generator) -> F32:
    """One periodic tile, grey levels: value noise over 8 octaves plus sharp random shapes."""
    tex = np.zeros((_TILE, _TILE), np.float32)
    for cell in (256, 128, 64, 32, 16, 8, 4, 2):
        tex += np.float32((cell / 256.0) ** 0.12) * _value_noise(rng, cell)
    tex = 128.0 + 16.0 * tex
    canvas = np.zeros((_TILE, _TILE), np.float32)
    for _ in range(int(rng.integers(25, 45))):
        value = float(rng.uniform(-70, 70))
        kind = int(rng.integers(3))
        c = (int(rng.integers(_TILE)), int(rng.integers(_TILE)))
        size = int(rng.integers(6, 70))
        if kind == 0:
            box = (c, (float(size), float(rng.integers(6, 70))), float(rng.uniform(0, 90)))
            pts = np.round(np.asarray(cv2.boxPoints(box))).astype(np.int32)
            cv2.fillConvexPoly(canvas, pts, float(value), lineType=cv2.LINE_AA)
        elif kind == 1:
            cv2.circle(canvas, c, size // 2, value, -1, lineType=cv2.LINE_AA)
        else:
            end = (c[0] + int(rng.integers(-80, 80)), c[1] + int(rng.integers(-80, 80)))
            cv2.line(canvas, c, end, value, int(rng.integers(2, 6)), lineType=cv2.LINE_AA)
    tex += canvas
    return np.clip(tex, 8.0, 247.0).astype(np.float32)


def _build_atlas(rng: np.random.Generator, n_tiles: int) -> tuple[U8, tuple[int, int], tuple[int, ...]]:
    """Stack of mip levels (level L below level L-1) of a grid of wrap-padded tiles; last tile flat.

    uint8: cv2.remap interpolates 8-bit images in integer fixed point (the same on every CPU).
    """
    cols = min(n_tiles, 4)
    rows = (n_tiles + cols - 1) // cols
    stride = _TILE + 2 * _GUTTER
    level0 = np.full((rows * stride, cols * stride), 128.0, np.float32)
    for k in range(n_tiles):
        tile = _texture_tile(rng) if k < n_tiles - 1 else np.full((_TILE, _TILE), _FLAT_GREY, np.float32)
        r, c = divmod(k, cols)
        padded = np.pad(tile, _GUTTER, mode='wrap')
        level0[r * stride : (r + 1) * stride, c * stride : (c + 1) * stride] = padded
    levels: list[F32] = [level0]
    for _ in range(1, _LEVELS):  # 2x2 box filter
        p = levels[-1]
        levels.append((p[0::2, 0::2] + p[1::2, 0::2] + p[0::2, 1::2] + p[1::2, 1::2]) * np.float32(0.25))
    stacked = np.zeros((sum(lv.shape[0] for lv in levels), level0.shape[1]), np.uint8)
    level_y = []
    y = 0
    for lv in levels:
        stacked[y : y + lv.shape[0], : lv.shape[1]] = np.clip(np.rint(lv), 0, 255).astype(np.uint8)
        level_y.append(y)
        y += lv.shape[0]
    return stacked, (cols, rows), tuple(level_y)


def _corridor(b: _Builder, rng: np.random.Generator) -> dict[str, float]:
    w, h = 3.0, 2.8
    x0, x1, y1, xe = -4.0, 16.0, 10.0, 60.0
    hw = w / 2
    tx = 0.01
    length, width = xe - x0 + hw + 3, y1 + w + 2
    b.rect(_vec(x0 - hw - 1, -hw - 1, 0), _vec(1, 0, 0), _vec(0, 1, 0), length, width, 0.015)  # floor
    b.rect(_vec(x0 - hw - 1, y1 + hw + 1, h), _vec(1, 0, 0), _vec(0, -1, 0), length, width, 0.015)  # ceiling
    b.box(x0 + hw, x1 - hw, hw, y1 - hw, 0, h, tx)  # inner block of the ring
    b.box(x0 - hw - 1, xe + 1, -hw - 1, -hw, 0, h, tx)  # south wall (right of the straight run)
    b.box(x0 - hw - 1, x0 - hw, -hw, y1 + hw, 0, h, tx)  # west wall
    b.box(x0 - hw - 1, x1 + hw + 1, y1 + hw, y1 + hw + 1, 0, h, tx)  # north wall
    b.box(x1 + hw, xe, hw, y1 + hw, 0, h, tx)  # east block (left of the straight run beyond x1)
    b.box(xe, xe + 1, -hw, hw, 0, h, tx)  # end wall
    # doors and cabinets along the walls
    for x in np.arange(x0 + 2.0, xe - 2.0, 4.5):
        jitter = float(rng.uniform(-0.8, 0.8))
        xa = float(x) + jitter
        if rng.random() < 0.5:
            b.box(xa, xa + 1.0, -hw, -hw + 0.06, 0, 2.1, tx)
        else:
            b.box(xa, xa + 0.9, -hw, -hw + 0.45, 0, float(rng.uniform(0.8, 1.6)), tx)
        if xa > x1 + hw + 1 and rng.random() < 0.6:
            b.box(xa + 1.5, xa + 2.4, hw - 0.4, hw, 0, float(rng.uniform(0.8, 1.9)), tx)
    for y in (3.0, 6.5):
        b.box(x1 + hw - 0.06, x1 + hw, y, y + 1.0, 0, 2.1, tx)
        b.box(x0 - hw, x0 - hw + 0.06, y, y + 1.0, 0, 2.1, tx)
    return dict(height=1.5, speed=1.0, x0=x0, x1=x1, y1=y1, r=2.5, end=xe - 2.0, sky=150.0)


def _street(b: _Builder, rng: np.random.Generator) -> dict[str, float]:
    w = 12.0
    x0, x1, y1, xe = -20.0, 60.0, 40.0, 220.0
    hw = w / 2
    walk = 2.0
    tx = 0.02
    b.rect(_vec(x0 - 150, -150, 0), _vec(1, 0, 0), _vec(0, 1, 0), xe - x0 + 300, y1 + 300, 0.03)

    def frontage(a: float, a_end: float, front0: float, sign: float, along_x: bool = True) -> None:
        """Buildings along x (or y) in [a, a_end], front at y (or x) = front0, extending away by sign."""
        while a < a_end:
            length = float(rng.uniform(8, 22))
            setback = float(rng.uniform(0, 2.0))
            depth = float(rng.uniform(8, 14))
            height = float(rng.uniform(7, 26))
            end = min(a + length, a_end)
            front = front0 + sign * setback
            back = front + sign * depth
            near, far = min(front, back), max(front, back)
            if along_x:
                b.box(a, end, near, far, 0, height, tx)
            else:
                b.box(near, far, a, end, 0, height, tx)
            a = end + float(rng.uniform(0, 4.0))

    m = hw + walk
    frontage(x0 - 30, xe + 10, -m, -1.0)  # south side of the straight run
    frontage(x0 + m, x1 - m, m, 1.0)  # inner block, south face
    frontage(x0 + m, x1 - m, y1 - m, -1.0)  # inner block, north face
    frontage(x0 - 30, x1 + m + 20, y1 + m, 1.0)  # north of the loop
    frontage(-m + 0.5, y1 + m, x0 - m, -1.0, along_x=False)  # west of the loop
    frontage(x1 + m, xe, m, 1.0)  # north side of the straight run beyond the loop
    frontage(m + 12.0, y1 - m, x1 + m, 1.0, along_x=False)  # east of the loop's east street
    b.box(xe + 12, xe + 24, -m - 10, m + 10, 0, 20, tx)  # end of the street
    for x in np.arange(x0 + 5, xe - 5, 9.0):  # parked cars along the kerbs
        if rng.random() < 0.45:
            xa = float(x) + float(rng.uniform(-2, 2))
            b.box(xa, xa + 4.4, -hw + 0.3, -hw + 2.1, 0.15, 1.5, 0.01)
    return dict(height=1.6, speed=5.0, x0=x0, x1=x1, y1=y1, r=8.0, end=xe, sky=200.0)


def _yard(b: _Builder, rng: np.random.Generator) -> dict[str, float]:
    x0, x1, y1, xe = -6.0, 20.0, 14.0, 60.0
    tx = 0.01
    b.rect(_vec(-60, -60, 0), _vec(1, 0, 0), _vec(0, 1, 0), xe + 120, y1 + 120, 0.02)
    # fences around the yard
    b.box(x0 - 18, xe + 20, -18, -17.7, 0, 2.5, 0.015)
    b.box(x0 - 18, xe + 20, y1 + 17.7, y1 + 18, 0, 2.5, 0.015)
    b.box(x0 - 18, x0 - 17.7, -17.7, y1 + 17.7, 0, 2.5, 0.015)
    b.box(xe + 19.7, xe + 20, -17.7, y1 + 17.7, 0, 2.5, 0.015)
    segments = [((x0, 0.0), (xe, 0.0)), ((x1, 0.0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, 0.0))]

    def clearance(px: float, py: float) -> float:
        best = np.inf
        for (ax, ay), (bx, by) in segments:
            dx, dy = bx - ax, by - ay
            u = np.clip(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy), 0, 1)
            best = min(best, math.hypot(px - ax - u * dx, py - ay - u * dy))
        return float(best)

    placed = 0
    while placed < 40:
        px = float(rng.uniform(x0 - 12, xe + 10))
        py = float(rng.uniform(-12, y1 + 12))
        sx, sy = float(rng.uniform(0.4, 2.5)), float(rng.uniform(0.4, 2.5))
        if clearance(px, py) < 1.8 + math.hypot(sx, sy) / 2:
            continue
        b.box(px - sx / 2, px + sx / 2, py - sy / 2, py + sy / 2, 0, float(rng.uniform(0.3, 2.5)), tx,
              yaw=float(rng.uniform(0, math.pi / 2)))
        placed += 1
    return dict(height=1.2, speed=1.5, x0=x0, x1=x1, y1=y1, r=3.0, end=xe - 3.0, sky=200.0)


_SCENE_BUILDERS = {'corridor': _corridor, 'street': _street, 'yard': _yard}
_N_TILES = 8


def make_scene(name: str, seed: int = 0, textureless: float = 0.0) -> Scene:
    """Build scene ``name`` (one of SCENES); ``textureless`` = fraction of surfaces left flat."""
    if name not in _SCENE_BUILDERS:
        raise SynthError(f'unknown scene {name!r}; accepted: {", ".join(SCENES)}')
    if not 0.0 <= textureless <= 1.0:
        raise SynthError(f'textureless fraction {textureless} out of range; accepted: 0..1')
    rng = np.random.default_rng([seed, SCENES.index(name)])
    atlas, tiles, level_y = _build_atlas(rng, _N_TILES)
    b = _Builder(rng, _N_TILES, textureless)
    lay = _SCENE_BUILDERS[name](b, rng)
    sky = lay['sky']
    return Scene(
        name=name,
        surfaces=tuple(b.surfaces),
        atlas=atlas,
        atlas_tiles=tiles,
        atlas_level_y=level_y,
        camera_height_m=lay['height'],
        speed_mps=lay['speed'],
        loop_x0=lay['x0'],
        loop_x1=lay['x1'],
        loop_y1=lay['y1'],
        corner_radius_m=lay['r'],
        straight_end_m=lay['end'],
        sky_grey=sky,
        sky_bgr=(min(255.0, sky * 1.15), sky * 0.95, sky * 0.8),
    )


# --------------------------------------------------------------------------------------------
# Trajectories


def _rot_z(yaw: float) -> FloatArray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_rpy(roll: float, pitch: float, yaw: float) -> FloatArray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (body x fwd, y left, z up)."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return _rot_z(yaw) @ ry @ rx


class _Path:
    """Planar path of lines and left arcs, parameterised by arc length s (metres).

    It runs from ``start`` through ``corners`` (interior points rounded into arcs of ``radius``)
    and, if ``closed``, back to ``start``.
    """

    def __init__(self, start: tuple[float, float], corners: Sequence[tuple[float, float]], radius: float,
                 closed: bool) -> None:
        pts = [start, *corners] + ([start] if closed else [])
        self.pieces: list[tuple[str, Any]] = []
        pos = np.array(start, float)
        for i in range(1, len(pts) - 1):
            a, c, nxt = np.array(pts[i - 1], float), np.array(pts[i], float), np.array(pts[i + 1], float)
            d_in = (c - a) / np.linalg.norm(c - a)
            d_out = (nxt - c) / np.linalg.norm(nxt - c)
            t_in = c - d_in * radius
            self._line(pos, t_in)
            normal = np.array([-d_in[1], d_in[0]])  # left of the heading
            centre = t_in + normal * radius
            self.pieces.append(('arc', (centre, radius, math.atan2(d_in[1], d_in[0]), math.pi / 2)))
            pos = c + d_out * radius
        self._line(pos, np.array(pts[-1], float))
        self.lengths = [self._length(p) for p in self.pieces]
        self.total = float(sum(self.lengths))

    def _line(self, a: FloatArray, b: FloatArray) -> None:
        if np.linalg.norm(b - a) > 1e-9:
            self.pieces.append(('line', (a.copy(), b.copy())))

    @staticmethod
    def _length(piece: tuple[str, Any]) -> float:
        kind, p = piece
        if kind == 'line':
            return float(np.linalg.norm(p[1] - p[0]))
        return float(p[1] * p[3])

    def at(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading rad) at arc length s (clamped to the path; closed paths are not wrapped)."""
        s = min(max(s, 0.0), self.total)
        for piece, length in zip(self.pieces, self.lengths, strict=True):
            if s <= length or piece is self.pieces[-1]:
                kind, p = piece
                f = s / length if length > 0 else 0.0
                if kind == 'line':
                    a, b = p
                    xy = a + (b - a) * f
                    return float(xy[0]), float(xy[1]), math.atan2(b[1] - a[1], b[0] - a[0])
                centre, r, heading0, sweep = p
                heading = heading0 + sweep * f
                ang = heading - math.pi / 2
                return float(centre[0] + r * math.cos(ang)), float(centre[1] + r * math.sin(ang)), heading
            s -= length
        raise AssertionError('unreachable')


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Left-camera poses of a sequence: ``T_world_cam[i]`` (4x4, optical frame) at ``stamps_ns[i]``."""

    name: str
    stamps_ns: tuple[int, ...]
    T_world_cam: tuple[FloatArray, ...]
    speed_mps: float


def _jitter(rng: np.random.Generator, peak_rate_dps: Sequence[float]) -> list[tuple[FloatArray, FloatArray,
                                                                               FloatArray]]:
    """Per axis: amplitudes (rad), frequencies (Hz), phases of 3 sinusoids; peak rate bounded."""
    out = []
    for peak in peak_rate_dps:
        freqs = rng.uniform(0.15, 1.2, size=3)
        weights = rng.uniform(0.3, 1.0, size=3)
        # sum of |A_k| * 2 pi f_k = peak rate (rad/s): a hard bound on |d angle / dt|
        amps = weights * math.radians(peak) / float(np.sum(weights * 2 * math.pi * freqs))
        out.append((amps, freqs, rng.uniform(0, 2 * math.pi, size=3)))
    return out


def make_trajectory(
    name: str,
    scene: Scene,
    frames: int,
    rate_hz: float,
    speed_mps: float | None = None,
    seed: int = 0,
) -> Trajectory:
    """Poses of the left camera for ``frames`` frames at ``rate_hz`` along a path of ``scene``.

    - ``straight``: along +x from the origin at ``speed_mps`` (default: the scene's speed).
    - ``turn``: along +x, a left turn of 90 deg at the loop's first corner (radius
      ``scene.corner_radius_m``) placed mid-sequence, then along +y.
    - ``loop``: once round the scene's loop rectangle (left turns) in the sequence's duration
      unless ``speed_mps`` is given; ends where it started.
    - ``handheld``: the ``turn`` path at walking speed (<= 1.2 m/s) with hand-held rotational jitter
      (roll / pitch / yaw peak rates 10 / 15 / 20 deg/s, together <= 30 deg/s on top of the path's
      yaw rate) and 2-3 cm bob and sway.
    """
    if name not in TRAJECTORIES:
        raise SynthError(f'unknown trajectory {name!r}; accepted: {", ".join(TRAJECTORIES)}')
    _check_positive('frames', frames)
    _check_positive('rate_hz', rate_hz)
    if speed_mps is not None:
        _check_positive('speed_mps', speed_mps)
    duration = frames / rate_hz
    r = scene.corner_radius_m
    corner = (scene.loop_x1, 0.0)
    if name == 'loop':
        path = _Path((0.0, 0.0), [corner, (scene.loop_x1, scene.loop_y1), (scene.loop_x0, scene.loop_y1),
                                  (scene.loop_x0, 0.0)], r, closed=True)
        speed = path.total / duration if speed_mps is None else speed_mps
    elif name == 'straight':
        path = _Path((0.0, 0.0), [(scene.straight_end_m, 0.0)], r, closed=False)
        speed = scene.speed_mps if speed_mps is None else speed_mps
    else:
        path = _Path((0.0, 0.0), [corner, (scene.loop_x1, scene.loop_y1)], r, closed=False)
        speed = scene.speed_mps if speed_mps is None else speed_mps
        if name == 'handheld' and speed_mps is None:
            speed = min(speed, 1.2)
    distance = speed * (frames - 1) / rate_hz
    s0 = 0.0
    if name in ('turn', 'handheld'):
        s_corner = scene.loop_x1 - r + r * math.pi / 4  # arc length at the middle of the turn
        s0 = max(0.0, s_corner - distance / 2)
    limit = path.total * (1.0 if name != 'loop' else 1e9)
    if s0 + distance > limit + 1e-9:
        raise SynthError(
            f'trajectory {name!r} at {speed:g} m/s for {frames} frames at {rate_hz:g} Hz travels '
            f'{distance:.1f} m but scene {scene.name!r} allows {path.total - s0:.1f} m; '
            'lower --speed or --frames, or raise --rate'
        )
    rng = np.random.default_rng([seed, 1000 + TRAJECTORIES.index(name)])
    jit = _jitter(rng, (10.0, 15.0, 20.0)) if name == 'handheld' else None
    stamps: list[int] = []
    poses: list[FloatArray] = []
    for i in range(frames):
        t = i / rate_hz
        s = s0 + speed * t
        if name == 'loop':
            s = s % path.total
        x, y, heading = path.at(s)
        z = scene.camera_height_m
        roll = pitch = yaw = 0.0
        if jit is not None:
            # scalar libm sin (not numpy's CPU-dependent SIMD kernels) keeps poses bit-reproducible
            roll, pitch, yaw = (
                sum(ak * math.sin(2 * math.pi * fk * t + pk) for ak, fk, pk in zip(a, f, ph, strict=True))
                for a, f, ph in jit
            )
            z += 0.02 * math.sin(2 * math.pi * 1.8 * t)
            sway = 0.03 * math.sin(2 * math.pi * 0.9 * t)
            x, y = x - sway * math.sin(heading), y + sway * math.cos(heading)
        T_world_body = np.eye(4)
        T_world_body[:3, :3] = _rot_z(heading) @ _rot_rpy(roll, pitch, yaw)
        T_world_body[:3, 3] = (x, y, z)
        poses.append(T_world_body @ T_BODY_CAM)
        stamps.append(STAMP0_NS + round(i * 1e9 / rate_hz))
    return Trajectory(name, tuple(stamps), tuple(poses), float(speed))


MAX_RIGHT_ROTATION_DEG = 10.0  # a mis-rectified rig, not another camera


def _check_right_rotation(angles: Any) -> None:
    """SynthError unless angles is three finite numbers within +-MAX_RIGHT_ROTATION_DEG degrees."""
    try:
        vals = [float(a) for a in angles]
    except (TypeError, ValueError):
        vals = []
    if len(vals) != 3 or not all(math.isfinite(a) and abs(a) <= MAX_RIGHT_ROTATION_DEG for a in vals):
        raise SynthError(
            f'right camera rotation must be 3 angles (x, y, z) in deg within +-{MAX_RIGHT_ROTATION_DEG:g}, '
            f'got {angles!r}'
        )


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise SynthError(f'{name} must be a positive number, got {value!r}')


# --------------------------------------------------------------------------------------------
# Rendering


@dataclasses.dataclass(frozen=True, eq=False)
class StereoFrame:
    """One rendered stereo frame with ground truth of the left camera.

    ``left`` / ``right``: uint8 (H,W) mono8 or (H,W,3) bgr8 rectified images. ``disparity_px``:
    float32 (H,W) left disparity, NaN where no surface. ``depth_m``: float32 (H,W) optical-axis
    depth of the left camera, NaN where no surface; ``right_depth_m`` likewise for the right.
    ``nonocc``: bool (H,W), left pixels whose surface point is also the one seen by the right
    camera (left-right depth check). ``T_world_cam``: 4x4 pose of the left optical frame in the
    world (REP-103). ``stamp_ns``: integer nanoseconds. ``surface_id``: int16, 0 = sky.
    """

    index: int
    stamp_ns: int
    T_world_cam: FloatArray
    left: npt.NDArray[np.uint8]
    right: npt.NDArray[np.uint8]
    disparity_px: F32
    depth_m: F32
    right_depth_m: F32
    nonocc: npt.NDArray[np.bool_]
    surface_id: npt.NDArray[np.int16]


class _View:
    """Ray-cast buffers of one camera: depth, texel coordinates, surface id (0 = nothing)."""

    def __init__(self, z: F32, s: F32, t: F32, ids: npt.NDArray[np.int16], plane_h: F32) -> None:
        self.z, self.s, self.t, self.ids = z, s, t, ids
        self.plane_h = plane_h  # per surface id: |distance| of the camera from the surface plane (m)


class Renderer:
    """Renders rectified stereo pairs of a scene for a pinhole rig (vectorised ray casting).

    ``noise_sigma``: Gaussian sensor noise in grey levels (independent per pixel, frame and
    camera; seeded). ``exposure``: relative amplitude of a slow exposure (gain) change between
    frames, the same for both cameras of a frame (0.1 = +-10 %, period 6 s of stamp time).
    ``right_rotation_deg``: rotation (deg) of the right camera about the ideal right optical x, y,
    z axes (in that order, ``R = Rz @ Ry @ Rx``) away from the ideal rectified rig that ``model``
    describes: the images are then mis-rectified by it (a positive x rotation moves the right
    image's content down by about fy * tan(angle) px).
    """

    def __init__(
        self,
        scene: Scene,
        model: StereoCameraModel,
        encoding: str = 'mono8',
        noise_sigma: float = 0.0,
        exposure: float = 0.0,
        seed: int = 0,
        right_rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        _check_right_rotation(right_rotation_deg)
        if encoding not in ENCODINGS:
            raise SynthError(f'unknown encoding {encoding!r}; accepted: {", ".join(ENCODINGS)}')
        if not (math.isfinite(noise_sigma) and noise_sigma >= 0):
            raise SynthError(f'noise sigma must be >= 0 grey levels, got {noise_sigma!r}')
        if not (math.isfinite(exposure) and 0 <= exposure < 1):
            raise SynthError(f'exposure change must be in [0, 1), got {exposure!r}')
        self.scene, self.model, self.encoding = scene, model, encoding
        self.noise_sigma, self.exposure, self.seed = noise_sigma, exposure, seed
        self.T_cam_right = np.eye(4)  # the right optical frame in the left one
        self.T_cam_right[0, 3] = model.baseline_m
        if any(right_rotation_deg):
            rx, ry, rz = (math.radians(a) for a in right_rotation_deg)
            self.T_cam_right[:3, :3] = _rot_rpy(rx, ry, rz)
        w, h = model.width, model.height
        self.fx, self.fy, self.cx, self.cy = model.fx, model.fy, model.cx, model.cy
        self.baseline_m = model.baseline_m
        self._xr = ((np.arange(w, dtype=np.float64) - self.cx) / self.fx).astype(np.float32)[None, :]
        self._yr = ((np.arange(h, dtype=np.float64) - self.cy) / self.fy).astype(np.float32)[:, None]
        ray2 = 1.0 + self._xr.astype(np.float64) ** 2 + self._yr.astype(np.float64) ** 2  # |ray|^2, ray z = 1
        self._d15 = (ray2 * np.sqrt(np.sqrt(ray2))).astype(np.float32)  # |ray|^1.5
        surf = scene.surfaces
        n = len(surf)
        inv_texel = np.array([1.0 / s_.texel_m for s_ in surf])
        self._corners = np.stack([s_.corners() for s_ in surf])  # (n,4,3) world
        self._origins = np.stack([s_.origin for s_ in surf])
        self._normals = np.stack([s_.normal for s_ in surf])
        self._axes_s = np.stack([s_.axis_s for s_ in surf]) * inv_texel[:, None]  # texels per metre
        self._axes_t = np.stack([s_.axis_t for s_ in surf]) * inv_texel[:, None]
        self._size_s = [s_.size_s_m / s_.texel_m for s_ in surf]  # texels
        self._size_t = [s_.size_t_m / s_.texel_m for s_ in surf]
        self._offset_s = [s_.offset_texels[0] for s_ in surf]
        self._offset_t = [s_.offset_texels[1] for s_ in surf]
        self._inv_texel_fx = np.concatenate([[0.0], inv_texel / self.fx])  # 0 for the sky
        cols, _ = scene.atlas_tiles
        stride = _TILE + 2 * _GUTTER
        # per surface id: tile origin in the level-0 atlas (+ 0.5: texel centres), grey and colour gain;
        # id 0 (sky) samples the flat tile with the gain that turns its grey into the sky's
        self._tile_x = np.zeros(n + 1, np.float32)
        self._tile_y = np.zeros(n + 1, np.float32)
        self._gain = np.zeros(n + 1, np.float32)
        self._tint = np.zeros((n + 1, 3), np.float32)
        tiles = [_N_TILES - 1] + [s_.tile for s_ in surf]
        for i, tile in enumerate(tiles):
            r, c = divmod(tile, cols)
            self._tile_x[i] = c * stride + _GUTTER + 0.5
            self._tile_y[i] = r * stride + _GUTTER + 0.5
        self._gain[0] = scene.sky_grey / _FLAT_GREY
        self._tint[0] = np.array(scene.sky_bgr) / _FLAT_GREY
        for i, s_ in enumerate(surf, start=1):
            self._gain[i] = s_.shade
            self._tint[i] = np.array(s_.tint_bgr) * s_.shade

    # -- geometry ------------------------------------------------------------------------------

    def _cast(self, T_world_cam: FloatArray) -> _View:
        """Nearest hit of every pixel ray: depth z (m, _FAR_M = none), texel coords s, t, surface id."""
        w, h = self.model.width, self.model.height
        zb = np.full((h, w), _FAR_M, np.float32)
        sb = np.zeros((h, w), np.float32)
        tb = np.zeros((h, w), np.float32)
        ib = np.zeros((h, w), np.int16)
        R_cw = T_world_cam[:3, :3].T
        p_cw = -R_cw @ T_world_cam[:3, 3]
        normals = self._normals @ R_cw.T  # camera frame
        origins = self._origins @ R_cw.T + p_cw
        plane = np.einsum('ij,ij->i', normals, origins)  # n . X = plane for X on the surface
        axes_s = self._axes_s @ R_cw.T
        axes_t = self._axes_t @ R_cw.T
        s0 = np.einsum('ij,ij->i', axes_s, origins)
        t0 = np.einsum('ij,ij->i', axes_t, origins)
        corners = self._corners @ R_cw.T + p_cw  # (n,4,3)
        plane_h = np.concatenate([[1.0], np.maximum(np.abs(plane), 1e-9)]).astype(np.float32)
        candidates = np.flatnonzero((plane < -1e-9) & (corners[:, :, 2] >= _NEAR_M).any(axis=1))
        xr, yr = self._xr, self._yr
        for k in candidates.tolist():
            box = self._screen_box(corners[k])
            if box is None:
                continue
            u0, u1, v0, v1 = box
            nx, ny, nz = normals[k].tolist()
            sx, sy, sz = axes_s[k].tolist()
            tx, ty, tz = axes_t[k].tolist()
            xs, ys = xr[:, u0:u1], yr[v0:v1, :]
            with np.errstate(divide='ignore'):
                z = float(plane[k]) / (nx * xs + (ny * ys + nz))
            s = z * (sx * xs + (sy * ys + sz))
            t = z * (tx * xs + (ty * ys + tz))
            sk, tk = float(s0[k]), float(t0[k])
            zs = zb[v0:v1, u0:u1]
            m = z < zs
            m &= z > _NEAR_M
            m &= s >= sk
            m &= s <= sk + self._size_s[k]
            m &= t >= tk
            m &= t <= tk + self._size_t[k]
            np.copyto(zs, z, where=m)
            s -= sk - self._offset_s[k]  # texel coordinates incl. the surface's texture offset
            t -= tk - self._offset_t[k]
            np.copyto(sb[v0:v1, u0:u1], s, where=m)
            np.copyto(tb[v0:v1, u0:u1], t, where=m)
            np.copyto(ib[v0:v1, u0:u1], k + 1, where=m)
        return _View(zb, sb, tb, ib, plane_h)

    def _screen_box(self, corners_c: FloatArray) -> tuple[int, int, int, int] | None:
        """Pixel bounding box (u0, u1, v0, v1) of a rectangle clipped at the near plane, or None."""
        zc = corners_c[:, 2]
        if (zc >= _NEAR_M).all():
            p = corners_c
        else:
            poly: list[FloatArray] = []
            for i in range(4):
                a, b = corners_c[i], corners_c[(i + 1) % 4]
                if a[2] >= _NEAR_M:
                    poly.append(a)
                if (a[2] >= _NEAR_M) != (b[2] >= _NEAR_M):
                    poly.append(a + (_NEAR_M - a[2]) / (b[2] - a[2]) * (b - a))
            p = np.array(poly)
        u = self.fx * p[:, 0] / p[:, 2] + self.cx
        v = self.fy * p[:, 1] / p[:, 2] + self.cy
        w, h = self.model.width, self.model.height
        u0 = max(0, math.floor(float(u.min())))
        u1 = min(w, math.ceil(float(u.max())) + 1)
        v0 = max(0, math.floor(float(v.min())))
        v1 = min(h, math.ceil(float(v.max())) + 1)
        if u0 >= u1 or v0 >= v1:
            return None
        return u0, u1, v0, v1

    # -- shading -------------------------------------------------------------------------------

    def _shade(self, view: _View, gain: float) -> F32:
        """Trilinear mip-mapped atlas lookup; returns grey levels (H,W) or (H,W,3) float32 (no noise)."""
        ids = view.ids.astype(np.intp)
        tile = np.float32(_TILE)
        s = view.s - np.floor(view.s * np.float32(1.0 / _TILE)) * tile  # wrap into the periodic tile
        t = view.t - np.floor(view.t * np.float32(1.0 / _TILE)) * tile
        # footprint of a pixel on the surface in texels: geometric mean of its extent across the ray,
        # range / fx, and along the most stretched direction, range / (fx cos(incidence)); with h the
        # distance of the camera to the plane, cos(incidence) = |h| / range and range = z |ray|:
        # rho = (z |ray|)^1.5 / (fx sqrt(|h|)) (sharper than the max-axis rule, little aliasing)
        per_id = (self._inv_texel_fx / np.sqrt(view.plane_h)).astype(np.float32)
        z = view.z
        rho = np.sqrt(z)
        rho *= z
        rho *= self._d15
        rho *= per_id.take(ids)  # 0 for the sky: level 0
        mant, expo = np.frexp(rho)  # rho = (2 mant) 2^(expo-1), log2 ~ expo - 1 + (2 mant - 1)
        lod = mant * np.float32(2.0)
        lod += (expo - 2).astype(np.float32)
        np.clip(lod, 0.0, _LEVELS - 1, out=lod)
        level = lod.astype(np.int32)
        frac = lod - np.floor(lod)
        tx, ty = self._tile_x.take(ids), self._tile_y.take(ids)
        tx += s
        ty += t
        h0 = np.float32(self.scene.atlas_level_y[1])  # rows of level 0; level L starts at 2 h0 (1 - 2^-L)
        samples = []
        for lv in (level, np.minimum(level + 1, _LEVELS - 1)):
            scale = np.ldexp(np.float32(1.0), -lv)
            mx = tx * scale
            mx -= np.float32(0.5)
            my = ty * scale
            my += np.float32(2.0) * h0 - np.float32(0.5)
            scale *= np.float32(2.0) * h0
            my -= scale
            sample = cv2.remap(self.scene.atlas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            samples.append(np.asarray(sample).astype(np.float32))
        tex = samples[1] - samples[0]
        tex *= frac
        tex += samples[0]
        g = np.float32(gain)
        if self.encoding == 'mono8':
            out = tex * self._gain.take(ids)
        else:
            out = tex[:, :, None] * self._tint.take(ids, axis=0)
        if gain != 1.0:
            out *= g
        return out

    # -- public --------------------------------------------------------------------------------

    def render(self, T_world_cam: FloatArray, index: int = 0, stamp_ns: int = STAMP0_NS) -> StereoFrame:
        """Render frame ``index`` (selects the noise) at ``stamp_ns`` (selects the exposure).

        ``T_world_cam`` is the pose of the left optical frame; the right camera is at
        ``T_world_cam @ T_cam_right`` = ``[I | (baseline_m, 0, 0)]`` (``[R | ...]`` with a right
        rotation, in which case ``right_depth_m`` and ``nonocc`` are those of the turned camera
        and ``nonocc`` is approximate; ``disparity_px`` stays the ideal rig's).
        """
        t_s = (stamp_ns - STAMP0_NS) * 1e-9
        gain = 1.0 + self.exposure * math.sin(2 * math.pi * t_s / 6.0 + 0.7) if self.exposure else 1.0
        images = []
        views = []
        for cam, T in enumerate((T_world_cam, T_world_cam @ self.T_cam_right)):
            view = self._cast(T)
            img = self._shade(view, gain)
            if self.noise_sigma > 0:
                rng = np.random.default_rng([self.seed, index, cam, 7])
                img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(self.noise_sigma)
            np.rint(img, out=img)
            np.clip(img, 0, 255, out=img)
            images.append(img.astype(np.uint8))
            views.append(view)
        left, right = views
        nan = np.float32(np.nan)
        depth: F32 = np.where(left.ids > 0, left.z, nan).astype(np.float32, copy=False)
        rdepth: F32 = np.where(right.ids > 0, right.z, nan).astype(np.float32, copy=False)
        disparity: F32 = (np.float32(self.fx * self.baseline_m) / depth).astype(np.float32, copy=False)
        return StereoFrame(
            index=index,
            stamp_ns=int(stamp_ns),
            T_world_cam=np.array(T_world_cam, dtype=np.float64),
            left=images[0],
            right=images[1],
            disparity_px=disparity,
            depth_m=depth,
            right_depth_m=rdepth,
            nonocc=self._nonocc(disparity, depth, rdepth),
            surface_id=left.ids,
        )

    def _nonocc(self, disparity: F32, depth: F32, rdepth: F32) -> npt.NDArray[np.bool_]:
        """Left pixels whose point lands in the right image on a surface at the same depth (1 %)."""
        h, w = depth.shape
        u = np.arange(w, dtype=np.float32)[None, :]
        ur = np.rint(u - disparity)
        with np.errstate(invalid='ignore'):
            ok = (ur >= 0) & (ur <= w - 1)
        col = np.where(ok, ur, 0).astype(np.intp)
        zr = rdepth[np.arange(h)[:, None], col]
        with np.errstate(invalid='ignore'):
            return ok & (np.abs(zr - depth) <= np.float32(0.01) * depth)


# --------------------------------------------------------------------------------------------
# Sequences


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Everything that defines a synthetic sequence; validated on construction (SynthError).

    ``fx`` defaults to 0.7 * width (about 71 deg horizontal field of view), ``cx`` / ``cy`` to the
    image centre ((W-1)/2, (H-1)/2); ``baseline_m`` is the stereo baseline in metres.
    ``right_rotation_deg`` (rx, ry, rz): the right camera turned about its optical x, y, z axes
    while :meth:`camera_model` (the camera_info) still describes the ideal rig (see Renderer).
    """

    scene: str = 'corridor'
    trajectory: str = 'straight'
    frames: int = 100
    width: int = 640
    height: int = 480
    rate_hz: float = 10.0
    seed: int = 0
    encoding: str = 'mono8'
    noise_sigma: float = 1.0
    exposure: float = 0.0
    fx: float | None = None
    cx: float | None = None
    cy: float | None = None
    baseline_m: float = 0.12
    speed_mps: float | None = None
    textureless: float = 0.0
    right_rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.scene not in SCENES:
            raise SynthError(f'unknown scene {self.scene!r}; accepted: {", ".join(SCENES)}')
        if self.trajectory not in TRAJECTORIES:
            raise SynthError(f'unknown trajectory {self.trajectory!r}; accepted: {", ".join(TRAJECTORIES)}')
        if self.encoding not in ENCODINGS:
            raise SynthError(f'unknown encoding {self.encoding!r}; accepted: {", ".join(ENCODINGS)}')
        for name in ('frames', 'width', 'height'):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise SynthError(f'{name} must be a positive integer, got {value!r}')
        if self.width < 16 or self.height < 16:
            raise SynthError(f'image size {self.width}x{self.height} too small; accepted: at least 16x16')
        _check_positive('rate_hz', self.rate_hz)
        _check_positive('baseline_m', self.baseline_m)
        if self.fx is not None:
            _check_positive('fx', self.fx)
        if self.speed_mps is not None:
            _check_positive('speed_mps', self.speed_mps)
        for name in ('cx', 'cy'):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise SynthError(f'{name} must be finite, got {value!r}')
        if not (math.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise SynthError(f'noise sigma must be >= 0 grey levels, got {self.noise_sigma!r}')
        if not (math.isfinite(self.exposure) and 0 <= self.exposure < 1):
            raise SynthError(f'exposure change must be in [0, 1), got {self.exposure!r}')
        if not 0.0 <= self.textureless <= 1.0:
            raise SynthError(f'textureless fraction must be in [0, 1], got {self.textureless!r}')
        _check_right_rotation(self.right_rotation_deg)

    def camera_model(self) -> StereoCameraModel:
        """The ideal rectified rig (frames ``stereo_left_optical`` / ``stereo_right_optical``)."""
        fx = 0.7 * self.width if self.fx is None else self.fx
        cx = (self.width - 1) / 2 if self.cx is None else self.cx
        cy = (self.height - 1) / 2 if self.cy is None else self.cy
        return StereoCameraModel.from_rectified(self.width, self.height, fx, cx, cy, self.baseline_m)


class Sequence_:  # noqa: N801 - avoids shadowing typing's Sequence
    """A configured sequence: scene, camera model, trajectory and renderer; iterate for frames."""

    def __init__(self, config: SynthConfig) -> None:
        self.config = config
        self.model = config.camera_model()
        self.scene = make_scene(config.scene, config.seed, config.textureless)
        self.trajectory = make_trajectory(
            config.trajectory, self.scene, config.frames, config.rate_hz, config.speed_mps, config.seed
        )
        self.renderer = Renderer(
            self.scene,
            self.model,
            config.encoding,
            config.noise_sigma,
            config.exposure,
            config.seed,
            config.right_rotation_deg,
        )

    def __len__(self) -> int:
        return self.config.frames

    def frame(self, index: int) -> StereoFrame:
        """Render frame ``index`` of the sequence."""
        return self.renderer.render(
            self.trajectory.T_world_cam[index], index, self.trajectory.stamps_ns[index]
        )

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self.frame(i)


def make_sequence(**kwargs: Any) -> Sequence_:
    """Shortcut: ``make_sequence(scene='yard', trajectory='loop', frames=50, width=320, ...)``."""
    return Sequence_(SynthConfig(**kwargs))
