"""Houses: floor plans, typed rooms, doorways, stairs, viewpoints and navigable edges.

A floor is a rectangle cut into rooms around a straight corridor (a "double-loaded" plan, the commonest
house layout): a band of rooms on each side of the corridor, each with a door onto it, and one to three
large rooms at the corridor's far end (living room, kitchen, dining room on the ground floor). Some deep
band rooms lose a small back room (an en-suite bathroom or closet) reached only through them, and a few
extra doors join neighbouring rooms, so the room graph has loops and dead ends like a real house.

Two-floor houses share the corridor position on both floors and reserve the first slot of one band for a
stairs room: a U-shaped flight whose viewpoints climb from the ground-floor corridor to the upper one.

Viewpoints follow a jittered grid in each room (about ``spacing`` metres apart, the Matterport scanning
density) plus one in front of each door on either side; edges join nearby viewpoints of one room and the
two door-front viewpoints of each doorway. Positions are rounded once, here, so every length computed later
(gold distances, shortest paths) agrees with what the written files give.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

WALL_MARGIN = 0.55      # viewpoints keep this far from walls (a tripod does not stand in a corner)
DOOR_FRONT = 0.75       # door-front viewpoints stand this far inside the room
DOOR_CLEAR = 1.3        # grid points this close to a door-front point are dropped (it replaces them)
MIN_VP_GAP = 0.9        # no two viewpoints of a room closer than this
MIN_ROOM_SIDE = 2.4


@dataclass
class Room:
    id: int
    type: str
    floor: int
    rect: tuple[float, float, float, float]   # x0, y0, x1, y1 (metres)
    z: float                                    # floor level (metres)
    role: str                                   # corridor | band | end | back | stairs (how it was made)

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) * (y1 - y0)

    def contains(self, x: float, y: float, pad: float = 0.0) -> bool:
        x0, y0, x1, y1 = self.rect
        return x0 - pad <= x <= x1 + pad and y0 - pad <= y <= y1 + pad


@dataclass
class Door:
    a: int                      # room ids
    b: int
    pos: tuple[float, float]    # centre of the opening on the shared wall
    normal: tuple[float, float]  # unit vector pointing from room a into room b
    z: float                    # floor level of the opening
    width: float


@dataclass
class House:
    scan: str
    floors: int
    rooms: list[Room]
    doors: list[Door]
    positions: np.ndarray = None         # (V, 3) camera positions, rounded
    heights: np.ndarray = None           # (V,) camera height above the floor under it
    vp_room: list[int] = field(default_factory=list)
    vp_kind: list[str] = field(default_factory=list)   # grid | door | stair
    edges: list[tuple[int, int]] = field(default_factory=list)
    objects: list = field(default_factory=list)        # filled by objects.place_objects
    graph: nx.Graph = None


# ----------------------------------------------------------------------------------------------- floor plan

def _split_run(rng, length: float, lo: float, hi: float) -> list[float]:
    """Cut [0, length] into pieces of lo..hi metres (the last absorbs a short remainder)."""
    cuts, x = [0.0], 0.0
    while length - x > hi:
        x += float(rng.uniform(lo, hi))
        if length - x < MIN_ROOM_SIDE:
            break
        cuts.append(x)
    cuts.append(length)
    return cuts


def _shared_wall(r1: Room, r2: Room):
    """The wall segment two rectangles share: (axis, coordinate, lo, hi) or None. axis 'x' = vertical
    wall at x = coordinate spanning y in [lo, hi]."""
    a, b = r1.rect, r2.rect
    eps = 1e-6
    for axis, (p, q, s, t) in (("x", (0, 2, 1, 3)), ("y", (1, 3, 0, 2))):
        for c1, c2 in ((a[q], b[p]), (a[p], b[q])):
            if abs(c1 - c2) < eps:
                lo, hi = max(a[s], b[s]), min(a[t], b[t])
                if hi - lo > 1.2:
                    return axis, c1, lo, hi
    return None


def _make_door(rng, r1: Room, r2: Room, z: float, at: float | None = None) -> Door | None:
    wall = _shared_wall(r1, r2)
    if wall is None:
        return None
    axis, c, lo, hi = wall
    width = float(rng.uniform(0.85, 1.2))
    m = min(0.6 + width / 2, (hi - lo) / 2)
    t = float(np.clip(at, lo + m, hi - m)) if at is not None else float(rng.uniform(lo + m, hi - m))
    if axis == "x":
        pos = (c, t)
        normal = (1.0, 0.0) if r1.rect[2] <= c + 1e-6 else (-1.0, 0.0)
    else:
        pos = (t, c)
        normal = (0.0, 1.0) if r1.rect[3] <= c + 1e-6 else (0.0, -1.0)
    return Door(r1.id, r2.id, pos, normal, z, width)


def _floor_plan(rng, rooms: list[Room], doors: list[Door], floor: int, z: float, W: float, H: float,
                corridor: tuple[float, float], stairs: Room | None) -> Room:
    """Cut one floor into rooms (appended to ``rooms``) and doors; returns its corridor."""
    yc, wc = corridor
    xe = round(W * float(rng.uniform(0.55, 0.75)), 2)

    def add(rect, role):
        r = Room(len(rooms), "", floor, tuple(round(v, 2) for v in rect), z, role)
        rooms.append(r)
        return r

    hall = add((0.0, yc, xe, yc + wc), "corridor")
    band_rooms = []
    for y0, y1, top in ((0.0, yc, False), (yc + wc, H, True)):
        x_start = 0.0
        if top and stairs is not None:
            x_start = stairs.rect[2]   # the stairs slot is the same rectangle on both floors
        cuts = _split_run(rng, xe - x_start, 2.6, 4.6)
        for xa, xb in zip(cuts[:-1], cuts[1:]):
            rect = [x_start + xa, y0, x_start + xb, y1]
            depth = y1 - y0
            back = None
            if depth > 5.3 and xb - xa > 2.7 and rng.random() < 0.35:
                # a back room away from the corridor, reached through its front room
                bd = float(rng.uniform(2.0, 2.6))
                if top:
                    back, rect[3] = (rect[0], y1 - bd, rect[2], y1), y1 - bd
                else:
                    back, rect[1] = (rect[0], y0, rect[2], y0 + bd), y0 + bd
            front = add(rect, "band")
            band_rooms.append(front)
            doors.append(_make_door(rng, hall, front, z))
            if back is not None:
                br = add(back, "back")
                doors.append(_make_door(rng, front, br, z))
    # rooms at the far end of the corridor, stacked along y; a cut never falls inside the corridor's width
    # (it snaps to the corridor's walls), so exactly one end room faces the corridor with a full doorway
    n_end = int(rng.integers(1, 4))
    ycuts = [0.0, H]
    for v in np.sort(rng.uniform(3.4, H - 3.4, n_end - 1)):
        v = float(v)
        if yc - 0.3 < v < yc + wc + 0.3:
            v = yc if v < yc + wc / 2 else yc + wc
        if all(abs(v - c) >= 3.2 for c in ycuts):
            ycuts.append(round(v, 2))
    ycuts.sort()
    end_rooms = [add((xe, ya, W, yb), "end") for ya, yb in zip(ycuts[:-1], ycuts[1:])]
    linked = False
    for er in end_rooms:
        if _shared_wall(hall, er) is not None:
            doors.append(_make_door(rng, hall, er, z, at=yc + wc / 2))
            linked = True
    for r1, r2 in zip(end_rooms[:-1], end_rooms[1:]):
        doors.append(_make_door(rng, r1, r2, z))
    assert linked, "corridor must reach the end rooms"
    # a few extra doors between neighbours make loops (kitchen-dining, jack-and-jill bathroom)
    for i, r1 in enumerate(band_rooms):
        for r2 in band_rooms[i + 1:] + end_rooms:
            if _shared_wall(r1, r2) is not None and rng.random() < 0.15:
                doors.append(_make_door(rng, r1, r2, z))
    return hall


# ----------------------------------------------------------------------------------------------- room types

_GROUND_END = ["living room", "kitchen", "dining room"]
_UPPER_END = ["family room", "bedroom", "living room"]
_LARGE = ["bedroom", "office", "family room", "bathroom", "library", "bedroom", "gym", "office", "dining room"]
_SMALL = ["bathroom", "laundry", "closet", "bathroom", "office", "closet", "laundry"]


def _assign_types(rng, rooms: list[Room], floors: int) -> None:
    """Give every room a type. Ground floors hold the living spaces, upper floors the bedrooms; every house
    gets a kitchen and at least two bedrooms and two bathrooms, so a room type alone rarely names a goal."""
    for r in rooms:
        if r.role == "corridor":
            r.type = "hallway"
        elif r.role == "stairs":
            r.type = "stairs"
        elif r.role == "back":
            r.type = "bathroom" if rng.random() < 0.6 else "closet"
    for floor in range(floors):
        ends = sorted((r for r in rooms if r.role == "end" and r.floor == floor), key=lambda r: -r.area)
        for r, t in zip(ends, _GROUND_END if floor == 0 else _UPPER_END):
            r.type = t
    free = [r for r in rooms if r.role == "band"]

    def count(t):
        return sum(r.type == t for r in rooms)

    def take(key, t):
        if free:
            r = min(free, key=key)
            free.remove(r)
            r.type = t

    top = floors - 1
    if count("kitchen") == 0:
        take(lambda r: (r.floor, -r.area, r.id), "kitchen")
    while count("bedroom") < 2 and free:        # the biggest rooms, upstairs first
        take(lambda r: (top - r.floor, -r.area, r.id), "bedroom")
    while count("bathroom") < 2 and free:       # the smallest rooms, upstairs first
        take(lambda r: (top - r.floor, r.area, r.id), "bathroom")
    large, small = list(_LARGE), list(_SMALL)
    for i in rng.permutation(len(free)):
        r = free[int(i)]
        pool = small if r.area < 9.5 else large
        if not pool:
            pool.extend(_SMALL if r.area < 9.5 else _LARGE)
        if r.floor > 0 and pool is large and rng.random() < 0.4:
            r.type = "bedroom"
        else:
            r.type = pool.pop(int(rng.integers(len(pool))))


# ----------------------------------------------------------------------------------------------- viewpoints

def _grid_points(rng, rect, spacing: float, jitter: float) -> list[tuple[float, float]]:
    x0, y0, x1, y1 = rect
    axes = []
    for lo, hi in ((x0, x1), (y0, y1)):
        length = hi - lo - 2 * WALL_MARGIN
        if length <= 0.4:
            axes.append([(lo + hi) / 2])
            continue
        n = max(1, 1 + int(length / spacing + 0.3))
        axes.append([(lo + hi) / 2] if n == 1 else list(np.linspace(lo + WALL_MARGIN, hi - WALL_MARGIN, n)))
    pts = []
    for x in axes[0]:
        for y in axes[1]:
            jx, jy = rng.uniform(-jitter, jitter, 2)
            pts.append((float(np.clip(x + jx, x0 + 0.35, x1 - 0.35)), float(np.clip(y + jy, y0 + 0.35, y1 - 0.35))))
    return pts


def _connect_components(g: nx.Graph, nodes: list[int], pos: np.ndarray) -> None:
    """Join the components of ``g`` restricted to ``nodes`` with their shortest bridging edges."""
    sub = g.subgraph(nodes)
    comps = [sorted(c) for c in nx.connected_components(sub)]
    comps.sort()
    while len(comps) > 1:
        best = None
        a = comps[0]
        for ci, b in enumerate(comps[1:], 1):
            d = np.linalg.norm(pos[a][:, None, :2] - pos[b][None, :, :2], axis=-1)
            k = np.unravel_index(int(np.argmin(d)), d.shape)
            if best is None or d[k] < best[0]:
                best = (d[k], a[k[0]], b[k[1]], ci)
        _, i, j, ci = best
        g.add_edge(i, j)
        comps[0] = sorted(a + comps.pop(ci))


def _through_door(p, q, d: Door) -> bool:
    """Whether the segment p-q (xy) crosses the wall of door ``d`` within its opening."""
    nx_, ny_ = d.normal
    wall = d.pos[0] * nx_ + d.pos[1] * ny_
    sp, sq = p[0] * nx_ + p[1] * ny_ - wall, q[0] * nx_ + q[1] * ny_ - wall
    if sp * sq >= 0:
        return False
    t = sp / (sp - sq)
    x, y = p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])
    return math.hypot(x - d.pos[0], y - d.pos[1]) <= d.width / 2


def build_house(rng, scan: str, floors: int, spacing: float, jitter: float, camera_height: float,
                floor_height: float) -> House:
    """A house with rooms, doors, viewpoints and edges (positions rounded to 4 decimals)."""
    if floors == 1:
        W, H = float(rng.uniform(17.0, 24.0)), float(rng.uniform(11.0, 14.5))
    else:
        W, H = float(rng.uniform(13.0, 17.5)), float(rng.uniform(10.0, 12.5))
    W, H = round(W, 2), round(H, 2)
    wc = round(float(rng.uniform(1.6, 2.2)), 2)
    yc = round(H * float(rng.uniform(0.42, 0.58)) - wc / 2, 2)
    rooms: list[Room] = []
    doors: list[Door] = []
    stairs = None
    if floors == 2:
        sw = round(float(rng.uniform(2.7, 3.2)), 2)
        stairs = Room(0, "stairs", 0, (0.0, yc + wc, sw, H), 0.0, "stairs")
        rooms.append(stairs)
    halls = [_floor_plan(rng, rooms, doors, f, f * floor_height, W, H, (yc, wc), stairs) for f in range(floors)]
    _assign_types(rng, rooms, floors)

    pos: list[tuple[float, float, float]] = []
    hgt: list[float] = []
    vp_room: list[int] = []
    kind: list[str] = []
    g = nx.Graph()

    def new_vp(x, y, floor_z, room, k):
        h = camera_height + float(rng.normal(0.0, 0.03))
        pos.append((round(x, 4), round(y, 4), round(floor_z + h, 4)))
        hgt.append(round(h, 4))
        vp_room.append(room)
        kind.append(k)
        g.add_node(len(pos) - 1)
        return len(pos) - 1

    door_vps: dict[tuple[int, int], int] = {}   # (door index, room id) -> viewpoint
    stair_ends = {}
    if stairs is not None:
        # U-shaped flight: up along the left side, a landing at the far wall, back along the right side
        x0, y0, x1, y1 = stairs.rect
        xa, xb, ym = x0 + 0.8, x1 - 0.8, (y0 + y1) / 2
        steps = [(xa, y0 + DOOR_FRONT, 0.0), (xa, ym, 1 / 3), ((xa + xb) / 2, y1 - 0.7, 0.5),
                 (xb, ym, 2 / 3), (xb, y0 + DOOR_FRONT, 1.0)]
        chain = [new_vp(x, y, t * floor_height, stairs.id, "stair") for x, y, t in steps]
        for i, j in zip(chain[:-1], chain[1:]):
            g.add_edge(i, j)
        for f, (x, vp) in enumerate(((xa, chain[0]), (xb, chain[-1]))):
            d = Door(halls[f].id, stairs.id, (x, y0), (0.0, 1.0), f * floor_height, 1.0)
            doors.append(d)
            stair_ends[len(doors) - 1] = vp
    for room in rooms:
        if room.role == "stairs":
            continue
        fronts = []
        for di, d in enumerate(doors):
            if room.id not in (d.a, d.b):
                continue
            if di in stair_ends and room.id == stairs.id:
                continue
            sign = 1.0 if room.id == d.b else -1.0
            x = d.pos[0] + sign * d.normal[0] * DOOR_FRONT
            y = d.pos[1] + sign * d.normal[1] * DOOR_FRONT
            fronts.append((di, x, y))
        kept: list[tuple[float, float, int | None]] = []
        for di, x, y in fronts:
            near = [k for k in kept if math.hypot(k[0] - x, k[1] - y) < MIN_VP_GAP]
            if near:   # two doors side by side share one viewpoint
                door_vps[(di, room.id)] = near[0][2]
                continue
            vp = new_vp(x, y, room.z, room.id, "door")
            door_vps[(di, room.id)] = vp
            kept.append((x, y, vp))
        for x, y in _grid_points(rng, room.rect, spacing, jitter):
            if all(math.hypot(k[0] - x, k[1] - y) >= (DOOR_CLEAR if k[2] is not None else MIN_VP_GAP)
                   for k in kept):
                kept.append((x, y, None))
                new_vp(x, y, room.z, room.id, "grid")
    P = np.array(pos, dtype=np.float64)
    # edges inside each room: every pair closer than 1.6 spacings (grid neighbours and most diagonals),
    # then bridge what is still apart
    link = 1.6 * spacing
    for room in rooms:
        nodes = [i for i, r in enumerate(vp_room) if r == room.id]
        if room.role == "stairs":
            continue
        for a_i, i in enumerate(nodes):
            for j in nodes[a_i + 1:]:
                if np.linalg.norm(P[i, :2] - P[j, :2]) <= link:
                    g.add_edge(i, j)
        _connect_components(g, nodes, P)
    # edges through doorways: the door-front viewpoints of the two sides, plus any other pair of the two
    # rooms close enough whose straight segment passes through the opening (a scanner sees through doors)
    for di, d in enumerate(doors):
        if di in stair_ends:
            g.add_edge(stair_ends[di], door_vps[(di, d.a)])
            continue
        g.add_edge(door_vps[(di, d.a)], door_vps[(di, d.b)])
        side_a = [i for i, r in enumerate(vp_room) if r == d.a]
        side_b = [j for j, r in enumerate(vp_room) if r == d.b]
        for i in side_a:
            for j in side_b:
                if np.linalg.norm(P[i, :2] - P[j, :2]) <= link and _through_door(P[i], P[j], d):
                    g.add_edge(i, j)
    assert nx.is_connected(g), "house graph must be connected"
    for i, j in g.edges:
        g[i][j]["weight"] = float(np.linalg.norm(P[i] - P[j]))
    house = House(scan, floors, rooms, doors, P, np.array(hgt), vp_room, kind,
                  sorted(tuple(sorted(e)) for e in g.edges), [], g)
    return house
