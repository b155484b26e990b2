"""Instructions from a gold path: events along the route, realised with templates and synonyms.

A route is first turned into events: the initial turn relative to the start heading, rooms left and
entered (hallways walked down, stairs climbed), turns at intermediate viewpoints, landmarks passed, and the
stop (the landmark next to the goal, and often its room). Each instruction realises the events with its
own choices: synonyms, clause templates, how clauses are joined into sentences, capitalisation, and which
optional events it leaves out. Dropping turns and landmarks at random is deliberate: like human R2R
instructions, not every turn is spelled out, so an agent must ground the words in what it sees rather than
execute them one by one.
"""

from __future__ import annotations

import math

from ..geometry import heading_elevation, wrap_angle
from .layout import House
from .objects import GENERIC

ROOM_WORDS = {
    "living room": ["living room", "living room", "lounge"],
    "hallway": ["hallway", "hall", "corridor"],
    "laundry": ["laundry room", "laundry"],
    "office": ["office", "study"],
    "family room": ["family room", "tv room"],
    "gym": ["gym", "exercise room"],
    "stairs": ["stairs", "staircase"],
}
OBJECT_WORDS = {
    "refrigerator": ["refrigerator", "fridge"],
    "sofa": ["sofa", "couch"],
    "tv": ["tv", "television"],
    "kitchen#island": ["kitchen island", "island"],
    "bathtub": ["bathtub", "tub"],
    "trash#can": ["trash can", "bin"],
    "dining#table": ["dining table", "table"],
    "coffee#table": ["coffee table", "table"],
    "plant": ["plant", "potted plant"],
    "nightstand": ["nightstand", "night stand", "bedside table"],
    "washing#machine": ["washing machine", "washer"],
    "office#chair": ["office chair", "desk chair"],
    "dresser": ["dresser", "chest of drawers"],
    "armchair": ["armchair", "arm chair"],
}


def _pick(rng, seq):
    return seq[int(rng.random() * len(seq))]


def room_word(rng, rtype: str) -> str:
    return _pick(rng, ROOM_WORDS.get(rtype, [rtype]))


def object_word(rng, name: str) -> str:
    return _pick(rng, OBJECT_WORDS.get(name, [name.replace("#", " ")]))


def turn_class(angle: float) -> str:
    """Name of a turn by its signed angle (radians, positive = right)."""
    a = math.degrees(float(wrap_angle(angle)))
    if abs(a) < 25:
        return "straight"
    side = "right" if a > 0 else "left"
    if abs(a) < 60:
        return "slight " + side
    if abs(a) < 140:
        return side
    return "around"


_TURN = {
    "straight": ["go straight", "walk forward", "continue straight", "head straight ahead", "keep going forward",
                 "walk straight"],
    "slight left": ["turn slightly left", "bear left", "veer left", "go slightly left", "take a slight left"],
    "slight right": ["turn slightly right", "bear right", "veer right", "go slightly right",
                     "take a slight right"],
    "left": ["turn left", "take a left", "make a left", "go left", "turn to your left", "make a left turn"],
    "right": ["turn right", "take a right", "make a right", "go right", "turn to your right",
              "make a right turn"],
    "around": ["turn around", "turn around", "turn all the way around", "make a u-turn"],
}
_LEAVE = ["exit the {r}", "leave the {r}", "walk out of the {r}", "go out of the {r}", "step out of the {r}",
          "exit the {r} through the door"]
_ENTER = ["walk into the {r}", "enter the {r}", "go into the {r}", "head into the {r}", "step into the {r}",
          "walk into the {r}"]
_HALL = ["go down the {r}", "walk down the {r}", "walk along the {r}", "walk through the {r}",
         "head down the {r}", "enter the {r}"]
_STAIRS = {
    "up": ["go up the stairs", "walk up the stairs", "climb the stairs", "walk up the steps",
           "go up the staircase"],
    "down": ["go down the stairs", "walk down the stairs", "descend the stairs", "walk down the steps",
             "head down the staircase"],
}
_PASS = ["walk past the {o}", "go past the {o}", "pass the {o}", "walk by the {o}", "continue past the {o}"]
_TURN_AT = ["{t} at the {o}", "{t} by the {o}", "{t} after the {o}"]
_STOP = ["stop next to the {o}", "wait by the {o}", "stop in front of the {o}", "stand near the {o}",
         "stop when you reach the {o}", "wait next to the {o}", "stop beside the {o}", "stop at the {o}",
         "wait near the {o}"]
_STOP_ROOM = ["stop in the {r} next to the {o}", "wait in the {r} by the {o}", "stop in the {r} near the {o}",
              "stop inside the {r} in front of the {o}"]
_STOP_BARE = ["stop in the {r}", "wait in the {r}", "stop once you are in the {r}", "stop inside the {r}"]
_JOIN = [" and ", " then ", ", then ", " and then ", ", and ", ", "]


def route_events(house: House, path: list[int], heading: float, passed: list[int | None],
                 stop_obj: int | None) -> list[tuple]:
    """Events along ``path``: ("start", turn), ("leave", room), ("enter", room), ("stairs", up|down),
    ("turn", turn, landmark), ("pass", landmark), ("stop", landmark, room). ``passed[i]`` is the landmark
    object next to the i-th viewpoint or None."""
    P = house.positions[path]
    hd, _ = heading_elevation(P[:-1], P[1:])
    rooms = [house.vp_room[v] for v in path]
    rtype = [house.rooms[r].type for r in rooms]
    ev: list[tuple] = [("start", turn_class(hd[0] - heading))]
    for i in range(len(path) - 1):
        if i > 0:
            ev.append(("turn", turn_class(hd[i] - hd[i - 1]), passed[i]))
            if passed[i] is not None:
                ev.append(("pass", passed[i]))
        if rooms[i + 1] != rooms[i]:
            if rtype[i] not in ("hallway", "stairs"):
                ev.append(("leave", rtype[i]))
            if rtype[i + 1] == "stairs":
                j = i + 1
                while j + 1 < len(path) and rooms[j + 1] == rooms[i + 1]:
                    j += 1
                ev.append(("stairs", "up" if P[j, 2] > P[i, 2] else "down"))
            else:
                ev.append(("enter", rtype[i + 1]))
    if rtype[0] == "stairs":
        ev.insert(1, ("stairs", "up" if P[-1, 2] > P[0, 2] else "down"))
    entered = rooms[-1] != rooms[0]
    ev.append(("stop", stop_obj, rtype[-1], entered))
    return ev


def realise(rng, house: House, events: list[tuple], mentions: list | None = None) -> str:
    """One instruction from ``events`` with fresh random choices (10-40 words). With ``mentions`` (a list),
    it is filled with what the instruction says, in order, one tuple per clause: ("start", turn),
    ("turn", turn, landmark or None), ("pass", landmark), ("leave", room type), ("enter", room type),
    ("stairs", up|down), ("stop", landmark or None, room type or None) (landmarks as object indices; the
    room of a stop only where the words name it). The random draws are the same with or without it."""
    for _ in range(40):
        said: list = []
        text = _realise_once(rng, house, events, said)
        if mentions is not None:
            mentions[:] = said
        n = len(text.split())
        if 10 <= n <= 40:
            return text
    # rare: a very short route with nothing to say or a long one with everything kept
    words = text.split()
    if len(words) > 40:
        return " ".join(words[:39]).rstrip(",.") + "."
    return "walk forward and " + text if len(words) >= 7 else "walk forward, look around, and " + text


_ONCE_IN = ["once you are in the {r}", "once inside the {r}", "when you get into the {r}",
            "after entering the {r}"]
_AFTER_STAIRS = {"up": ["at the top of the stairs", "once upstairs", "when you reach the top"],
                 "down": ["at the bottom of the stairs", "once downstairs", "when you reach the bottom"]}


class _Clauses(list):
    """Clauses of one instruction; a pending lead-in ("once inside the kitchen") opens the next one."""

    lead = ""

    def add(self, text: str) -> None:
        if self.lead:
            text, self.lead = f"{self.lead}, {text}", ""
        self.append(text)


def _realise_once(rng, house: House, events: list[tuple], said: list) -> str:
    clauses = _Clauses()
    p_turn = float(rng.uniform(0.4, 0.8))     # how talkative this instructor is about turns
    p_pass = float(rng.uniform(0.25, 0.7))
    used_landmarks: set[int] = set()
    for k, e in enumerate(events):
        kind = e[0]
        if kind == "start":
            if rng.random() < 0.85 and not (e[1] == "straight" and rng.random() < 0.4):
                clauses.add(_pick(rng, _TURN[e[1]]))
                said.append(e)
        elif kind == "turn":
            _, t, lm = e
            if t == "straight":
                if rng.random() < 0.12:
                    clauses.add(_pick(rng, _TURN["straight"]))
                    said.append(("turn", t, None))
            elif rng.random() < p_turn:
                if lm is not None and rng.random() < 0.4:
                    used_landmarks.add(lm)
                    o = object_word(rng, house.objects[lm].name)
                    clauses.add(_pick(rng, _TURN_AT).format(t=_pick(rng, _TURN[t]), o=o))
                    said.append(("turn", t, lm))
                else:
                    clauses.add(_pick(rng, _TURN[t]))
                    said.append(("turn", t, None))
        elif kind == "pass":
            if e[1] not in used_landmarks and rng.random() < p_pass:
                used_landmarks.add(e[1])
                clauses.add(_pick(rng, _PASS).format(o=object_word(rng, house.objects[e[1]].name)))
                said.append(e)
        elif kind == "leave":
            nxt = events[k + 1][0] if k + 1 < len(events) else ""
            if rng.random() < (0.55 if nxt in ("enter", "stairs") else 0.85):
                clauses.add(_pick(rng, _LEAVE).format(r=room_word(rng, e[1])))
                said.append(e)
        elif kind == "enter":
            templates = _HALL if e[1] == "hallway" else _ENTER
            last = k + 2 >= len(events)
            if e[1] != "hallway" and not last and rng.random() < 0.15:
                clauses.lead = _pick(rng, _ONCE_IN).format(r=room_word(rng, e[1]))
                said.append(e)
            elif rng.random() < 0.85:
                clauses.add(_pick(rng, templates).format(r=room_word(rng, e[1])))
                said.append(e)
        elif kind == "stairs":
            clauses.add(_pick(rng, _STAIRS[e[1]]))
            said.append(e)
            if rng.random() < 0.3:
                clauses.lead = _pick(rng, _AFTER_STAIRS[e[1]])
        elif kind == "stop":
            _, lm, rtype, entered = e
            r = room_word(rng, rtype)
            if lm is None:
                clauses.add(_pick(rng, _STOP_BARE).format(r=r))
                said.append(("stop", None, rtype))
            else:
                o = object_word(rng, house.objects[lm].name)
                if rng.random() < (0.3 if entered else 0.15):
                    clauses.add(_pick(rng, _STOP_ROOM).format(r=r, o=o))
                    said.append(("stop", lm, rtype))
                else:
                    clauses.add(_pick(rng, _STOP).format(o=o))
                    said.append(("stop", lm, None))
    if clauses.lead:
        clauses.append(clauses.lead)
    return _assemble(rng, clauses)


def _assemble(rng, clauses: list[str]) -> str:
    """Group clauses into sentences of one to three, with this instruction's joining and casing style."""
    capital = rng.random() < 0.7
    period = rng.random() < 0.85
    sentences, i = [], 0
    while i < len(clauses):
        k = int(rng.choice([1, 2, 2, 3]))
        group = clauses[i:i + k]
        i += k
        s = group[0]
        for c in group[1:]:
            s += _pick(rng, _JOIN) + c
        sentences.append(s)
    if capital:
        sentences = [s[0].upper() + s[1:] for s in sentences]
    text = ". ".join(sentences) if (capital or rng.random() < 0.5) else ", ".join(sentences)
    if period:
        text += "."
    return text


def landmark_near(house: House, visible: list[int], v: int, reach: float, avoid: frozenset = frozenset(),
                  same_room: bool = True, unique: bool = True) -> int | None:
    """The nearest non-generic object visible from viewpoint ``v`` whose footprint lies within ``reach``
    metres (horizontally); with ``unique``, only names that occur once in that object's room."""
    p = house.positions[v]
    room = house.vp_room[v]
    best, best_d = None, reach
    for k in visible:
        o = house.objects[k]
        if o.name in GENERIC or o.name in avoid or (same_room and o.room != room):
            continue
        if abs(o.center[2] - p[2]) > 2.0:        # across a floor (seen from the stairs)
            continue
        dx = max(abs(p[0] - o.center[0]) - o.size[0] / 2, 0.0)
        dy = max(abs(p[1] - o.center[1]) - o.size[1] / 2, 0.0)
        d = math.hypot(dx, dy)
        if d <= best_d:
            if unique and sum(x.name == o.name and x.room == o.room for x in house.objects) > 1:
                continue
            best, best_d = k, d
    return best
