"""Objects: placement by room type, visibility, and projection into the 36 views of each viewpoint.

Each room type has a catalogue of objects with sizes and a placement rule (against a wall, hung on a wall,
in the middle, in a corner, on the ceiling); a few objects appear in every kind of room (plant, picture,
lamp, rug, chair, window, light), so the same name shows up all over a house and a landmark must be matched
to the route, not just spotted. Boxes are axis-aligned (rooms are, so furniture against a wall is too).

Visibility is simple, without occlusion: a viewpoint sees the objects of its own room, and those of a room
joined to it by a doorway when it stands near that doorway and the object is not far. A visible object is
projected with a pinhole camera (60 degree vertical FOV, 640x480) into each of the 36 views; the 3-D box is
clipped by the near plane before projecting so boxes of objects half behind the camera stay exact, and the
2-D box is clipped to the image. Views where less than ``min_box_px`` remains in width or height are dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import IMAGE_H, IMAGE_W, NUM_VIEWS, VFOV, view_elevation, view_heading
from .layout import House, Room

# name, (width along the wall, depth, height) in metres, placement, probability, (min, max) count
_C = tuple[str, tuple[float, float, float], str, float, tuple[int, int]]
CATALOGUE: dict[str, list[_C]] = {
    "kitchen": [
        ("refrigerator", (0.9, 0.75, 1.8), "wall", 1.0, (1, 1)),
        ("oven", (0.75, 0.65, 0.9), "wall", 0.9, (1, 1)),
        ("sink", (0.8, 0.6, 0.9), "wall", 0.9, (1, 1)),
        ("kitchen#island", (1.8, 0.9, 0.92), "center", 0.55, (1, 1)),
        ("kitchen#cabinet", (1.2, 0.6, 0.9), "wall", 0.8, (1, 2)),
        ("microwave", (0.5, 0.4, 0.3), "wall_high", 0.6, (1, 1)),
        ("stool", (0.4, 0.4, 0.7), "center", 0.4, (1, 3)),
        ("dishwasher", (0.6, 0.6, 0.85), "wall", 0.4, (1, 1)),
        ("trash#can", (0.35, 0.35, 0.6), "corner", 0.5, (1, 1)),
    ],
    "bathroom": [
        ("toilet", (0.4, 0.7, 0.8), "wall", 1.0, (1, 1)),
        ("sink", (0.6, 0.5, 0.85), "wall", 0.9, (1, 1)),
        ("mirror", (0.8, 0.05, 0.9), "wall_high", 0.85, (1, 1)),
        ("bathtub", (1.6, 0.75, 0.6), "wall", 0.55, (1, 1)),
        ("shower", (0.9, 0.9, 2.0), "corner", 0.5, (1, 1)),
        ("towel", (0.5, 0.08, 0.7), "wall_high", 0.8, (1, 2)),
        ("bath#cabinet", (0.8, 0.5, 0.85), "wall", 0.5, (1, 1)),
        ("toilet#paper", (0.15, 0.12, 0.15), "wall_mid", 0.4, (1, 1)),
    ],
    "bedroom": [
        ("bed", (1.6, 2.0, 0.6), "wall", 1.0, (1, 1)),
        ("nightstand", (0.5, 0.45, 0.55), "wall", 0.8, (1, 2)),
        ("dresser", (1.2, 0.5, 0.9), "wall", 0.6, (1, 1)),
        ("wardrobe", (1.2, 0.6, 2.0), "wall", 0.45, (1, 1)),
        ("tv", (1.1, 0.1, 0.65), "wall_high", 0.3, (1, 1)),
        ("curtain", (1.4, 0.1, 2.2), "wall_hang", 0.5, (1, 1)),
        ("pillow", (0.6, 0.4, 0.2), "center_low", 0.3, (1, 2)),
    ],
    "living room": [
        ("sofa", (2.2, 0.9, 0.85), "wall", 1.0, (1, 1)),
        ("coffee#table", (1.1, 0.6, 0.45), "center", 0.85, (1, 1)),
        ("tv", (1.3, 0.1, 0.75), "wall_high", 0.75, (1, 1)),
        ("armchair", (0.85, 0.85, 0.9), "center", 0.7, (1, 2)),
        ("fireplace", (1.5, 0.5, 1.1), "wall", 0.45, (1, 1)),
        ("bookshelf", (1.0, 0.35, 1.9), "wall", 0.4, (1, 1)),
        ("piano", (1.5, 0.6, 1.2), "wall", 0.2, (1, 1)),
        ("cushion", (0.45, 0.2, 0.45), "center_low", 0.3, (1, 2)),
    ],
    "family room": [
        ("sofa", (2.0, 0.9, 0.85), "wall", 0.9, (1, 1)),
        ("tv", (1.2, 0.1, 0.7), "wall_high", 0.7, (1, 1)),
        ("pool#table", (2.4, 1.3, 0.8), "center", 0.3, (1, 1)),
        ("armchair", (0.85, 0.85, 0.9), "center", 0.5, (1, 1)),
        ("bookshelf", (1.0, 0.35, 1.9), "wall", 0.3, (1, 1)),
        ("coffee#table", (1.0, 0.6, 0.45), "center", 0.5, (1, 1)),
    ],
    "dining room": [
        ("dining#table", (1.8, 1.0, 0.75), "center", 1.0, (1, 1)),
        ("dining#chair", (0.45, 0.45, 0.95), "center", 0.9, (2, 4)),
        ("chandelier", (0.7, 0.7, 0.6), "ceiling", 0.6, (1, 1)),
        ("sideboard", (1.6, 0.5, 0.9), "wall", 0.5, (1, 1)),
        ("vase", (0.25, 0.25, 0.4), "center_low", 0.3, (1, 1)),
    ],
    "office": [
        ("desk", (1.4, 0.7, 0.75), "wall", 1.0, (1, 1)),
        ("office#chair", (0.6, 0.6, 1.0), "center", 0.9, (1, 1)),
        ("bookshelf", (1.0, 0.35, 1.9), "wall", 0.7, (1, 2)),
        ("computer", (0.5, 0.2, 0.45), "wall_mid", 0.6, (1, 1)),
        ("filing#cabinet", (0.45, 0.6, 1.0), "wall", 0.4, (1, 1)),
    ],
    "library": [
        ("bookshelf", (1.2, 0.35, 2.1), "wall", 1.0, (2, 3)),
        ("armchair", (0.85, 0.85, 0.9), "center", 0.8, (1, 2)),
        ("desk", (1.2, 0.6, 0.75), "wall", 0.4, (1, 1)),
        ("globe", (0.4, 0.4, 0.9), "center", 0.3, (1, 1)),
    ],
    "gym": [
        ("treadmill", (0.8, 1.8, 1.3), "wall", 0.8, (1, 1)),
        ("exercise#bike", (0.6, 1.2, 1.2), "center", 0.6, (1, 1)),
        ("weights", (0.8, 0.4, 0.5), "wall", 0.6, (1, 1)),
        ("mirror", (1.5, 0.05, 1.6), "wall_hang", 0.6, (1, 1)),
        ("bench", (1.2, 0.4, 0.45), "center", 0.5, (1, 1)),
    ],
    "laundry": [
        ("washing#machine", (0.6, 0.6, 0.85), "wall", 1.0, (1, 1)),
        ("dryer", (0.6, 0.6, 0.85), "wall", 0.8, (1, 1)),
        ("laundry#basket", (0.5, 0.4, 0.5), "corner", 0.6, (1, 1)),
        ("shelf", (1.0, 0.35, 1.6), "wall", 0.5, (1, 1)),
        ("sink", (0.6, 0.5, 0.85), "wall", 0.4, (1, 1)),
    ],
    "closet": [
        ("shelf", (1.0, 0.4, 1.8), "wall", 0.9, (1, 2)),
        ("clothes", (1.2, 0.5, 1.2), "wall_mid", 0.7, (1, 1)),
        ("shoe#rack", (0.8, 0.3, 0.6), "wall", 0.5, (1, 1)),
        ("box", (0.5, 0.4, 0.35), "corner", 0.4, (1, 2)),
    ],
    "hallway": [
        ("bench", (1.1, 0.4, 0.45), "wall", 0.3, (1, 1)),
        ("coat#rack", (0.5, 0.5, 1.7), "corner", 0.3, (1, 1)),
        ("console#table", (1.1, 0.35, 0.8), "wall", 0.35, (1, 1)),
        ("door", (0.9, 0.05, 2.05), "wall", 0.5, (1, 2)),
    ],
}
# shared by every room type: the reason "the plant" or "the picture" rarely pins down a place
SHARED: list[_C] = [
    ("picture", (0.7, 0.05, 0.5), "wall_hang", 0.5, (1, 2)),
    ("plant", (0.45, 0.45, 0.9), "corner", 0.3, (1, 1)),
    ("lamp", (0.35, 0.35, 1.4), "corner", 0.3, (1, 1)),
    ("rug", (1.6, 1.1, 0.02), "floor", 0.25, (1, 1)),
    ("chair", (0.5, 0.5, 0.9), "center", 0.25, (1, 1)),
    ("window", (1.2, 0.08, 1.2), "wall_hang", 0.35, (1, 1)),
    ("light", (0.4, 0.4, 0.15), "ceiling", 0.25, (1, 1)),
]
# names a sentence would use as a landmark (not the wall-paper of every room)
GENERIC = frozenset({"light", "window", "picture", "door", "railing", "stair", "toilet#paper", "box",
                     "pillow", "cushion", "rug", "curtain", "towel"})

NEAR = 0.05  # near plane (m)
FOCAL = (IMAGE_H / 2) / math.tan(VFOV / 2)


@dataclass
class Obj:
    id: int
    name: str
    room: int
    center: tuple[float, float, float]
    size: tuple[float, float, float]   # extent along x, y, z

    def corners(self) -> np.ndarray:
        c, s = np.asarray(self.center), np.asarray(self.size) / 2
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return c + signs * s


# ----------------------------------------------------------------------------------------------- placement

def _footprint_clear(x, y, sx, sy, taken, vps, pad=0.1) -> bool:
    for (ax, ay, bx, by) in taken:
        if abs(x - ax) * 2 < sx + bx + pad and abs(y - ay) * 2 < sy + by + pad:
            return False
    # floor-standing furniture never covers a viewpoint (the scanner stood there)
    return not any(abs(x - px) * 2 < sx + 0.5 and abs(y - py) * 2 < sy + 0.5 for px, py in vps)


def _place_one(rng, room: Room, size, rule: str, taken: list, vps: list, doors: list):
    x0, y0, x1, y1 = room.rect
    w, d, h = size
    for _ in range(12):
        if rule.startswith("wall"):
            side = int(rng.integers(4))          # 0: y0 wall, 1: x1, 2: y1, 3: x0
            along_x = side in (0, 2)
            sx, sy = (w, d) if along_x else (d, w)
            if (along_x and x1 - x0 < w + 0.3) or (not along_x and y1 - y0 < w + 0.3):
                continue
            if along_x:
                x = float(rng.uniform(x0 + w / 2 + 0.1, x1 - w / 2 - 0.1))
                y = y0 + d / 2 + 0.02 if side == 0 else y1 - d / 2 - 0.02
            else:
                y = float(rng.uniform(y0 + w / 2 + 0.1, y1 - w / 2 - 0.1))
                x = x1 - d / 2 - 0.02 if side == 1 else x0 + d / 2 + 0.02
            if any(math.hypot(x - dx, y - dy) < 0.6 + w / 2 for dx, dy in doors):
                continue                          # keep doorways free
            z = {"wall": h / 2, "wall_mid": 0.9 + h / 2, "wall_high": 1.35 + h / 2,
                 "wall_hang": float(rng.uniform(0.95, 1.25)) + h / 2}[rule]
            if rule == "wall_hang":
                z = min(z, 2.6 - h / 2)
            floor_standing = rule == "wall"
        elif rule == "corner":
            cx = x0 + w / 2 + 0.1 if rng.random() < 0.5 else x1 - w / 2 - 0.1
            cy = y0 + d / 2 + 0.1 if rng.random() < 0.5 else y1 - d / 2 - 0.1
            x, y, z, sx, sy, floor_standing = cx, cy, h / 2, w, d, True
        elif rule == "ceiling":
            x, y = float(rng.uniform(x0 + 0.8, x1 - 0.8)), float(rng.uniform(y0 + 0.8, y1 - 0.8))
            x, y, z, sx, sy, floor_standing = x, y, 2.6 - h / 2, w, d, False
        else:  # center, center_low (small things on the floor or furniture), floor (rugs)
            if x1 - x0 < w + 1.2 or y1 - y0 < d + 1.2:
                continue
            x = float(rng.uniform(x0 + w / 2 + 0.6, x1 - w / 2 - 0.6))
            y = float(rng.uniform(y0 + d / 2 + 0.6, y1 - d / 2 - 0.6))
            sx, sy = (w, d) if rng.random() < 0.5 else (d, w)
            z = {"center": h / 2, "center_low": 0.45 + h / 2, "floor": h / 2}[rule]
            floor_standing = rule == "center"
        if floor_standing and not _footprint_clear(x, y, sx, sy, taken, vps):
            continue
        if floor_standing:
            taken.append((x, y, sx, sy))
        return (x, y, room.z + z), (sx, sy, h)
    return None


def place_objects(rng, house: House) -> None:
    """Fill ``house.objects`` with objects for every room (ids numbered from 1 in room order)."""
    objs: list[Obj] = []
    for room in house.rooms:
        vps = [tuple(house.positions[i, :2]) for i, r in enumerate(house.vp_room) if r == room.id]
        doors = [d.pos for d in house.doors if room.id in (d.a, d.b)]
        taken: list = []
        if room.type == "stairs":
            tops = [house.positions[i, 2] - house.heights[i] for i, r in enumerate(house.vp_room) if r == room.id]
            stair_objects(room, max(tops), objs)
            continue
        for name, size, rule, p, (lo, hi) in CATALOGUE.get(room.type, []) + SHARED:
            if room.type == "hallway" and name in ("chair", "rug") and rng.random() < 0.5:
                continue
            if rng.random() >= p:
                continue
            for _ in range(int(rng.integers(lo, hi + 1))):
                placed = _place_one(rng, room, size, rule, taken, vps, doors)
                if placed is not None:
                    c, s = placed
                    objs.append(Obj(len(objs) + 1, name, room.id, tuple(round(v, 3) for v in c),
                                    tuple(round(v, 3) for v in s)))
    house.objects = objs


def stair_objects(room: Room, top: float, objs: list) -> None:
    """The flight itself and its railing, spanning the stairs room from its floor up to ``top``."""
    x0, y0, x1, y1 = room.rect
    rise = top - room.z
    for name, box in (("stair", ((x0 + x1) / 2, (y0 + y1) / 2, room.z + rise / 2, x1 - x0 - 0.2, y1 - y0 - 0.2,
                                 rise)),
                      ("railing", ((x0 + x1) / 2, (y0 + y1) / 2 - 0.3, room.z + rise / 2 + 0.5, 0.08,
                                   y1 - y0 - 1.2, rise))):
        cx, cy, cz, sx, sy, sz = box
        objs.append(Obj(len(objs) + 1, name, room.id, (round(cx, 3), round(cy, 3), round(cz, 3)),
                        (round(sx, 3), round(sy, 3), round(sz, 3))))


# ----------------------------------------------------------------------------------------------- visibility

def through_doorway(p: np.ndarray, c: np.ndarray, door) -> bool:
    """Whether the straight line from camera ``p`` to point ``c`` (both (3,), metres) passes through the opening
    of ``door``: it crosses the door's wall line between the two sides, within the opening's half-width (in
    plan; the caller keeps to rooms of one floor). Rooms are convex rectangles, so a line from a viewpoint to
    its own room's doorway and on into the room behind meets no other wall."""
    n = np.array(door.normal, dtype=np.float64)
    o = np.array(door.pos, dtype=np.float64)
    sp, sc = float((p[:2] - o) @ n), float((c[:2] - o) @ n)
    if sp * sc >= 0:  # both on one side of the wall
        return False
    q = p[:2] + (c[:2] - p[:2]) * (sp / (sp - sc))  # where the line meets the wall
    tangent = np.array([-n[1], n[0]])
    return abs(float((q - o) @ tangent)) <= door.width / 2


def visible_objects(house: House, door_reach: float, object_reach: float, doorway_sight: float = 0.0) -> list[list[int]]:
    """For each viewpoint, indices into ``house.objects`` of the objects it can see: its own room's, and
    those of a room behind a doorway within ``door_reach`` metres that are within ``object_reach``. With
    ``doorway_sight`` > 0, also those of a room behind a doorway of its room (on the same floor) that are
    within ``doorway_sight`` metres and whose centre it sees through the opening (:func:`through_doorway`), as
    one sees into the next room through an open door from across a room."""
    by_room: dict[int, list[int]] = {}
    centers = np.array([o.center for o in house.objects]) if house.objects else np.zeros((0, 3))
    for k, o in enumerate(house.objects):
        by_room.setdefault(o.room, []).append(k)
    floor_of = {r.id: r.floor for r in house.rooms}
    out = []
    for v, room in enumerate(house.vp_room):
        p = house.positions[v]
        seen = list(by_room.get(room, []))
        for d in house.doors:
            if room not in (d.a, d.b):
                continue
            other = d.b if room == d.a else d.a
            door_pt = np.array([d.pos[0], d.pos[1], d.z + 1.5])
            near = np.linalg.norm(p - door_pt) <= door_reach
            sight = doorway_sight > 0 and floor_of[room] == floor_of[other]
            if not (near or sight):
                continue
            for k in by_room.get(other, []):
                if k in seen:
                    continue
                dist = np.linalg.norm(centers[k] - p)
                if (near and dist <= object_reach) or (sight and dist <= doorway_sight
                                                        and through_doorway(p, centers[k], d)):
                    seen.append(k)
        out.append(sorted(seen))
    return out


# ----------------------------------------------------------------------------------------------- projection

def _view_axes() -> np.ndarray:
    """(36, 3, 3) rows: camera right, down, forward in world coordinates for each view."""
    ix = np.arange(NUM_VIEWS)
    h, e = view_heading(ix).astype(np.float64), view_elevation(ix).astype(np.float64)
    fwd = np.stack([np.sin(h) * np.cos(e), np.cos(h) * np.cos(e), np.sin(e)], -1)
    right = np.stack([np.cos(h), -np.sin(h), np.zeros_like(h)], -1)
    up = np.cross(right, fwd)
    return np.stack([right, -up, fwd], 1)


_AXES = _view_axes()
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])


def project_boxes(cam: np.ndarray, corners: np.ndarray, min_px: int) -> list[tuple[list[int], list[list[int]]]]:
    """Project (N, 8, 3) world box corners from camera positions ``cam`` ((3,) or one per box, (N, 3))
    into the 36 views.

    Returns per object (visible view indices, [x, y, w, h] integer boxes). The box of the part in front of
    the near plane is exact: the kept corners plus the points where box edges cross the near plane.
    """
    if len(corners) == 0:
        return []
    n = corners.shape[0]
    rel = (corners - np.asarray(cam).reshape(-1, 1, 3)).reshape(-1, 3)
    c = (rel @ _AXES.reshape(-1, 3).T).reshape(n, 8, NUM_VIEWS, 3).transpose(2, 0, 1, 3)  # (36, N, 8, 3)
    front = c[..., 2] > NEAR                               # (36, N, 8)
    u = IMAGE_W / 2 + FOCAL * c[..., 0] / np.where(front, c[..., 2], 1.0)
    v = IMAGE_H / 2 + FOCAL * c[..., 1] / np.where(front, c[..., 2], 1.0)
    ok = front
    # boxes cut by the near plane (a few per viewpoint): add the points where edges cross it
    straddle = front.any(-1) & ~front.all(-1)
    if straddle.any():
        sv, sn = np.nonzero(straddle)
        cs = c[sv, sn]                                     # (S, 8, 3)
        a, b = cs[:, _EDGES[:, 0]], cs[:, _EDGES[:, 1]]    # (S, 12, 3)
        za, zb = a[..., 2], b[..., 2]
        cross = (za - NEAR) * (zb - NEAR) < 0
        t = np.where(cross, (NEAR - za) / np.where(cross, zb - za, 1.0), 0.0)
        xing = a + t[..., None] * (b - a)                  # on the near plane where ``cross``
        pad = np.zeros(front.shape[:2] + (12,), dtype=bool)
        pad[sv, sn] = cross
        ux = np.zeros(pad.shape)
        vx = np.zeros(pad.shape)
        ux[sv, sn] = IMAGE_W / 2 + FOCAL * xing[..., 0] / NEAR
        vx[sv, sn] = IMAGE_H / 2 + FOCAL * xing[..., 1] / NEAR
        u, v, ok = np.concatenate([u, ux], -1), np.concatenate([v, vx], -1), np.concatenate([ok, pad], -1)
    big = 1e9
    x0 = np.clip(np.where(ok, u, big).min(-1), 0, IMAGE_W)
    x1 = np.clip(np.where(ok, u, -big).max(-1), 0, IMAGE_W)
    y0 = np.clip(np.where(ok, v, big).min(-1), 0, IMAGE_H)
    y1 = np.clip(np.where(ok, v, -big).max(-1), 0, IMAGE_H)
    xi0, yi0 = np.floor(x0).astype(np.int64), np.floor(y0).astype(np.int64)
    boxes = np.stack([xi0, yi0, np.ceil(x1).astype(np.int64) - xi0, np.ceil(y1).astype(np.int64) - yi0], -1)
    vis = ok.any(-1) & (x1 - x0 >= min_px) & (y1 - y0 >= min_px)   # (36, N)
    ks, views = np.nonzero(vis.T)                                  # sorted by object, then view
    picked = boxes[views, ks].tolist()
    out: list[tuple[list[int], list[list[int]]]] = [([], []) for _ in range(n)]
    for k, view, box in zip(ks.tolist(), views.tolist(), picked):
        out[k][0].append(view)
        out[k][1].append(box)
    return out
