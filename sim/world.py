"""Rooms the phone flies in: textured pybullet geometry, collision boxes and a landmark map (NED).

The room origin is the floor centre; NED z = -altitude. pybullet's world is z-up (``sim/frames.py``: D).
Each surface is an OBJ quad with UVs above 1 (the texture tiles), wound so that it faces into the room (the
tiny renderer culls back faces). Collisions use static boxes behind the surfaces, so a ray test hits the visible
surface. Room bodies carry the collision-filter bit :data:`RAY_GROUP` so ray tests can ignore the vehicle.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from sim.frames import D
from sim.textures import cached_text_file, texture_path

ROOMS = ("grasp_lab", "ces_stage", "ces_stripes")
RAY_GROUP = 0x10
"""Collision-filter group bit of every room body (use as ``collisionFilterMask`` in ray tests)."""
_WALL_THICKNESS = 0.2  # m, collision slabs behind each surface
_TEXTURE_SCALE = {"skyline": 4}  # texture size multiple: the skyline's tile spans 3 m, not about 1 m


class RoomError(ValueError):
    """Unknown room or bad room request."""


@dataclass(frozen=True, eq=False)
class Surface:
    """A textured rectangle in NED: centre (3,), in-plane axes u, v (unit, (3,)), half sizes [m], normal = u x v."""

    center_w: np.ndarray
    u_w: np.ndarray
    v_w: np.ndarray
    half_u: float
    half_v: float
    texture: str
    tile_m: float
    landmarks: int

    @property
    def normal_w(self) -> np.ndarray:
        """Unit normal pointing to the side the surface is seen from (3,)."""
        return np.cross(self.u_w, self.v_w)

    @property
    def area(self) -> float:
        """Area [m^2]."""
        return 4.0 * self.half_u * self.half_v


@dataclass(frozen=True, eq=False)
class RoomInfo:
    """What the rest of the sim knows about a built room. All coordinates NED [m].

    ``boxes`` are the axis-aligned collision boxes (min_w (3,), max_w (3,)) of walls, floor, ceiling and props,
    for drawing. ``landmarks_w`` (M, 3) are points on the textured surfaces, ``landmark_normals_w`` (M, 3) their
    surface normals.
    """

    name: str
    seed: int
    client_id: int
    interior_min_w: np.ndarray
    interior_max_w: np.ndarray
    obstacles: tuple[tuple[np.ndarray, np.ndarray], ...]
    boxes: tuple[tuple[np.ndarray, np.ndarray], ...]
    flight_min_w: np.ndarray
    flight_max_w: np.ndarray
    landmarks_w: np.ndarray
    landmark_normals_w: np.ndarray
    body_ids: tuple[int, ...] = field(default=())

    def contains(self, p_w: np.ndarray, margin: float = 0.0) -> bool:
        """True if the point is inside the room, at least ``margin`` [m] from walls, floor, ceiling and props."""
        p_w = np.asarray(p_w, float)
        if p_w.shape != (3,):
            raise RoomError(f"p_w must have shape (3,), got {p_w.shape}")
        if np.any(p_w < self.interior_min_w + margin) or np.any(p_w > self.interior_max_w - margin):
            return False
        for lo, hi in self.obstacles:
            if np.all(p_w > lo - margin) and np.all(p_w < hi + margin):
                return False
        return True

    def in_flight_volume(self, p_w: np.ndarray) -> bool:
        """True if the point is inside the room's nominal flying volume."""
        p_w = np.asarray(p_w, float)
        return bool(np.all(p_w >= self.flight_min_w) and np.all(p_w <= self.flight_max_w))


# ---------------------------------------------------------------------------------------------------------
# geometry helpers

def _quad_obj(surfaces: list[Surface]) -> str:
    """OBJ text (pybullet coordinates) for a list of surfaces, each one quad with tiled UVs."""
    lines = ["# phonepilot room surfaces"]
    for i, s in enumerate(surfaces):
        c, u, v = D @ s.center_w, D @ s.u_w, D @ s.v_w
        # D is a proper rotation, so the winding (u x v) is preserved.
        corners = [c - s.half_u * u - s.half_v * v, c + s.half_u * u - s.half_v * v,
                   c + s.half_u * u + s.half_v * v, c - s.half_u * u + s.half_v * v]
        su, sv = 2 * s.half_u / s.tile_m, 2 * s.half_v / s.tile_m
        uvs = [(0.0, 0.0), (su, 0.0), (su, sv), (0.0, sv)]
        n = np.cross(u, v)
        for q in corners:
            lines.append(f"v {q[0]:.6f} {q[1]:.6f} {q[2]:.6f}")
        for a, b in uvs:
            lines.append(f"vt {a:.6f} {b:.6f}")
        lines.append(f"vn {n[0]:.6f} {n[1]:.6f} {n[2]:.6f}")
        k, t = 4 * i, i + 1
        lines.append(f"f {k + 1}/{k + 1}/{t} {k + 2}/{k + 2}/{t} {k + 3}/{k + 3}/{t}")
        lines.append(f"f {k + 1}/{k + 1}/{t} {k + 3}/{k + 3}/{t} {k + 4}/{k + 4}/{t}")
    return "\n".join(lines) + "\n"


def _e(i: int) -> np.ndarray:
    out = np.zeros(3)
    out[i] = 1.0
    return out


def _box_surfaces(lo: np.ndarray, hi: np.ndarray, texture: str, tile_m: float, landmarks: int,
                  inward: bool) -> list[Surface]:
    """The six faces of a NED box. ``inward``: faces look into the box (a room), else out of it (a prop).

    Face order: -x, +x, -y, +y, top (-z, up), bottom (+z, down). Landmarks are spread by area.
    """
    c, h = (lo + hi) / 2.0, (hi - lo) / 2.0
    faces = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n_out = sign * _e(axis)
            n = -n_out if inward else n_out
            a, b = [(1, 2), (0, 2), (0, 1)][axis]
            u = _e(a)
            v = np.cross(n, u)
            faces.append((c + sign * h[axis] * _e(axis), u, v, h[a], h[b]))
    total = sum(4 * f[3] * f[4] for f in faces)
    out = []
    for center, u, v, hu, hv in faces:
        out.append(Surface(center, u, v, hu, hv, texture, tile_m, int(round(landmarks * 4 * hu * hv / total))))
    return out


def _slab_boxes(lo: np.ndarray, hi: np.ndarray, t: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Six collision slabs of thickness t around the interior box [lo, hi] (NED)."""
    boxes = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            blo, bhi = lo - t, hi + t  # new arrays; the slabs overlap at the room's edges
            if sign < 0:
                bhi[axis] = lo[axis]
            else:
                blo[axis] = hi[axis]
            boxes.append((blo, bhi))
    return boxes


@dataclass
class _Element:
    """One static body: a collision box (NED) with its textured visible surfaces."""

    lo: np.ndarray
    hi: np.ndarray
    surfaces: list[Surface]
    texture_seed: int


@dataclass
class _Spec:
    interior_lo: np.ndarray
    interior_hi: np.ndarray
    elements: list[_Element]
    obstacles: list[tuple[np.ndarray, np.ndarray]]
    flight_lo: np.ndarray
    flight_hi: np.ndarray


def _room_elements(lo: np.ndarray, hi: np.ndarray, looks: list[tuple[str, float, int]]) -> list[_Element]:
    """Walls/floor/ceiling of the interior box [lo, hi]: one slab per face, in the face order of
    :func:`_box_surfaces`; ``looks`` gives (texture, tile_m, landmarks) per face."""
    faces = _box_surfaces(lo, hi, "plain", 1.0, 0, inward=True)
    out = []
    for i, (f, slab, (tex, tile, n)) in enumerate(zip(faces, _slab_boxes(lo, hi, _WALL_THICKNESS), looks)):
        s = Surface(f.center_w, f.u_w, f.v_w, f.half_u, f.half_v, tex, tile, n)
        out.append(_Element(slab[0], slab[1], [s], i))
    return out


def _grasp_lab() -> _Spec:
    lo, hi = np.array([-2.5, -2.0, -5.0]), np.array([2.5, 2.0, 0.0])
    # walls -x, +x, -y, +y; ceiling (z = -5); floor (z = 0)
    looks = [("natural", 1.25, n) for n in (170, 220, 170, 170, 40, 200)]
    elements = _room_elements(lo, hi, looks)
    obstacles = [
        # in the +x corners, clear of the figure-8 (|x| <= 1.82 m, |y| <= 0.7 m where x > 1.5 m)
        (np.array([2.05, 1.45, -5.0]), np.array([2.35, 1.75, 0.0])),   # pillar
        (np.array([1.9, -1.9, -0.75]), np.array([2.45, -1.2, 0.0])),   # table (a solid block)
    ]
    for j, (blo, bhi) in enumerate(obstacles):
        faces = _box_surfaces(blo, bhi, "natural", 0.6, 60, inward=False)[:5]  # the bottom face is never seen
        elements.append(_Element(blo, bhi, faces, 10 + j))
    return _Spec(lo, hi, elements, obstacles, np.array([-2.0, -1.5, -3.0]), np.array([2.0, 1.5, 0.0]))


def _ces_stage() -> _Spec:
    lo, hi = np.array([-3.0, -2.5, -3.0]), np.array([3.0, 2.5, 0.0])
    # curtains -x; the skyline backdrop at +x (one tile spans its 3 m height); curtains -y, +y; ceiling; carpet
    # few landmarks: the backdrop's lines have few good corners and the carpet's are weak
    looks = [("plain", 2.0, 30), ("skyline", 3.0, 70), ("plain", 2.0, 30), ("plain", 2.0, 30),
             ("plain", 2.0, 10), ("carpet", 1.5, 90)]
    return _Spec(lo, hi, _room_elements(lo, hi, looks), [], np.array([-1.0, -1.5, -2.0]),
                 np.array([1.0, 1.5, 0.0]))


def _ces_stripes() -> _Spec:
    """The CES stage at its worst: a backdrop of pure vertical lines (no corners at all) over a plain floor. No
    VIO can hold its state here; it is the feature-starved case that failsafes must land from."""
    spec = _ces_stage()
    looks = [("plain", 2.0, 30), ("stripes", 1.0, 70), ("plain", 2.0, 30), ("plain", 2.0, 30),
             ("plain", 2.0, 10), ("plain", 1.5, 90)]
    return _Spec(spec.interior_lo, spec.interior_hi, _room_elements(spec.interior_lo, spec.interior_hi, looks), [],
                 spec.flight_lo, spec.flight_hi)


_BUILDERS = {"grasp_lab": _grasp_lab, "ces_stage": _ces_stage, "ces_stripes": _ces_stripes}


def flight_box(name: str) -> tuple[np.ndarray, np.ndarray]:
    """The room's flight box (min_w (3,), max_w (3,)) NED [m], without building the room (a geofence)."""
    if name not in _BUILDERS:
        raise RoomError(f"unknown room {name!r}; valid rooms: {', '.join(ROOMS)}")
    spec = _BUILDERS[name]()
    return spec.flight_lo.copy(), spec.flight_hi.copy()


def _sample_landmarks(surfaces: list[Surface], rng: np.random.Generator,
                      inset: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Uniform points on each surface (``landmarks`` per surface, ``inset`` [m] from its edges) and normals."""
    pts, normals = [], []
    for s in surfaces:
        if s.landmarks <= 0:
            continue
        a = rng.uniform(-1, 1, (s.landmarks, 2))
        hu, hv = max(s.half_u - inset, 0.0), max(s.half_v - inset, 0.0)
        pts.append(s.center_w + a[:, :1] * hu * s.u_w + a[:, 1:] * hv * s.v_w)
        normals.append(np.tile(s.normal_w, (s.landmarks, 1)))
    return np.concatenate(pts), np.concatenate(normals)


def build_room(client_id: int, name: str, seed: int = 0, texture_size: int = 256) -> RoomInfo:
    """Create the room ``name`` in pybullet client ``client_id`` and return its :class:`RoomInfo`.

    ``seed`` picks the textures and the landmark map (deterministic). Rooms: 'grasp_lab', 'ces_stage' (the CES skyline
    backdrop: repeated vertical lines, a few good features), 'ces_stripes' (pure vertical lines: none).
    """
    if name not in _BUILDERS:
        raise RoomError(f"unknown room {name!r}; valid rooms: {', '.join(ROOMS)}")
    spec = _BUILDERS[name]()
    cid = int(client_id)
    body_ids: list[int] = []
    boxes = []
    for el in spec.elements:
        kind = el.surfaces[0].texture
        center_w = (el.lo + el.hi) / 2.0
        center_p = D @ center_w
        shifted = [Surface(s.center_w - center_w, s.u_w, s.v_w, s.half_u, s.half_v, s.texture, s.tile_m,
                           s.landmarks) for s in el.surfaces]
        obj = cached_text_file(_quad_obj(shifted), "mesh.obj")
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(obj), meshScale=[1, 1, 1],
                                  rgbaColor=[1, 1, 1, 1], physicsClientId=cid)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=((el.hi - el.lo) / 2.0).tolist(), physicsClientId=cid)
        body = p.createMultiBody(baseMass=0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                 basePosition=center_p.tolist(), physicsClientId=cid)
        size = texture_size * _TEXTURE_SCALE.get(kind, 1)
        tex = p.loadTexture(str(texture_path(kind, 1000 * int(seed) + el.texture_seed, size)),
                            physicsClientId=cid)
        p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=cid)
        # static: group 2 (static) | RAY_GROUP; collide with everything but other statics
        p.setCollisionFilterGroupMask(body, -1, 2 | RAY_GROUP, 0xFFFF ^ (2 | RAY_GROUP), physicsClientId=cid)
        body_ids.append(body)
        boxes.append((el.lo.copy(), el.hi.copy()))

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), ROOMS.index(name), 7]))
    lm, normals = _sample_landmarks([sf for el in spec.elements for sf in el.surfaces], rng)
    # drop points hidden inside props (floor under the table) or facing out of the room (the pillar's top)
    probe = lm + 0.01 * normals
    free = np.all((probe > spec.interior_lo) & (probe < spec.interior_hi), axis=1)
    for lo, hi in spec.obstacles:
        free &= ~np.all((probe > lo) & (probe < hi), axis=1)
    lm, normals = lm[free], normals[free]
    return RoomInfo(
        name=name, seed=int(seed), client_id=cid,
        interior_min_w=spec.interior_lo.copy(), interior_max_w=spec.interior_hi.copy(),
        obstacles=tuple((lo.copy(), hi.copy()) for lo, hi in spec.obstacles),
        boxes=tuple((lo.copy(), hi.copy()) for lo, hi in boxes),
        flight_min_w=spec.flight_lo, flight_max_w=spec.flight_hi,
        landmarks_w=lm, landmark_normals_w=normals, body_ids=tuple(body_ids))
