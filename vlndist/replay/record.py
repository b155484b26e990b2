"""EpisodeRecord: one finished episode as ids, the unit the replay stores and samples.

The env is deterministic given an episode and the actions (:class:`vlndist.env.batch.BatchEnv`), so a record
keeps no observation: the learner re-simulates the episode (:func:`vlndist.replay.resim.resimulate`) and
gathers features from the FeatureStore. A stored decision costs 12 bytes (viewpoint 2, action 1, behaviour
log-probability 4, reward 4, oracle label 1) plus the episode's fixed fields shared by its T decisions.

Field choices:

- ``viewpoints`` (int16, T + 1): the *local* viewpoint index (within the episode's scan) where each decision
  was taken, plus the final position (where the episode ended). Not the walked trajectory: in the tree
  action space one decision can walk several viewpoints (a transfer), and positions aligned with decisions
  are what a learner indexes; the walk itself comes back from re-simulation. The viewpoints are redundant
  given the actions, which is the point: re-simulation checks them, so a changed episode list, env version
  or graph is an error instead of silently wrong observations. int16 holds any scan (R2R's largest has
  a few hundred viewpoints).
- ``behaviour_logp`` (float32, T): the acting policy's log-probability of each action, the denominator of
  the importance ratios of off-policy corrections (R2D2's stale-policy problem; V-trace/Retrace ratios).
  float16 would save 2 bytes a step but keeps 11 significant bits: measured on rollouts
  (``benchmarks/replay_size.py``) it puts up to 0.4 % into a step's ratio exp(logp' - logp) and up to ~1 %
  into an episode's product of ratios, for a saving the byte budget does not need.
- ``rewards`` (float32, T), ``actions`` (uint8, T: candidate indices, < 255), ``oracle_actions`` (uint8, T:
  the teacher / DAgger label, 255 = none).
- ``recurrent_state`` (float16, (K, H), optional): R2D2's stored recurrent state (Kapturowski et al. 2019,
  section 3): the actor's state *before* decisions 0, s, 2s, ... (``state_stride`` s, K = ceil(T / s)),
  flattened to H values (an LSTM's h and c concatenated). Only when a learner uses stored-state burn-in;
  with episodes of 6-15 steps the "burn-in from the episode start" strategy usually makes it unnecessary,
  and it is by far the largest field when present (2 H bytes per stored row).
- ``priority`` (float): the episode's replay priority (R2D2 actors compute initial priorities themselves);
  ``is_demo``: a demonstration (R2D3, Paine et al. 2019), stored in the replay's separate demo store.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .codec import loads, pack_array, require, unpack_array

NO_ORACLE = 255
MAX_STEPS = 65535  # episode lengths are stored as uint16 in snapshots
LOGP_TOLERANCE = 1e-5  # a log-probability above 0 by more than this is corrupt
RECORD_VERSION = 1

# field -> (dtype string as numpy writes it, what it is)
ARRAY_FIELDS = {
    "viewpoints": "<i2",
    "actions": "|u1",
    "behaviour_logp": "<f4",
    "rewards": "<f4",
    "oracle_actions": "|u1",
}
STATE_DTYPE = "<f2"


@dataclass(eq=False)
class EpisodeRecord:
    """One episode (T decisions) as ids; see the module docstring for each field's layout."""

    episode: int
    instr_id: str
    viewpoints: np.ndarray
    actions: np.ndarray
    behaviour_logp: np.ndarray
    rewards: np.ndarray
    oracle_actions: np.ndarray
    policy_version: int
    is_demo: bool = False
    priority: float = 1.0
    recurrent_state: np.ndarray | None = None
    state_stride: int = 0

    def __post_init__(self) -> None:
        self._coerce()
        self.validate()

    # --- checks ---------------------------------------------------------------------------------------
    def _coerce(self) -> None:
        """Convert array-likes to the field dtypes, refusing values that the conversion would change."""
        for name, dt in ARRAY_FIELDS.items():
            a = np.asarray(getattr(self, name))
            target = np.dtype(dt)
            if a.dtype != target:
                if a.dtype.kind not in "iuf":
                    _bad(name, f"dtype {a.dtype} is not numeric")
                if target.kind in "iu" and a.size:
                    info = np.iinfo(target)
                    if a.dtype.kind == "f" and not (np.isfinite(a).all() and (a == np.round(a)).all()):
                        _bad(name, "non-integer values")
                    if a.min() < info.min or a.max() > info.max:
                        _bad(name, f"values in [{a.min()}, {a.max()}] do not fit {target}")
                a = a.astype(target)
            setattr(self, name, np.ascontiguousarray(a))
        if self.recurrent_state is not None:
            s = np.asarray(self.recurrent_state)
            if s.dtype.kind != "f":
                _bad("recurrent_state", f"dtype {s.dtype} is not a float")
            self.recurrent_state = np.ascontiguousarray(s.astype(STATE_DTYPE))

    def validate(self) -> None:
        """Raise a ValueError naming the first field that is inconsistent or out of range."""
        if isinstance(self.episode, bool) or not isinstance(self.episode, (int, np.integer)) \
                or not 0 <= self.episode < 2**31:
            _bad("episode", f"expected an int in [0, 2^31), got {self.episode!r}")
        self.episode = int(self.episode)
        if not isinstance(self.instr_id, str) or not self.instr_id:
            _bad("instr_id", f"expected a non-empty str, got {self.instr_id!r}")
        if isinstance(self.policy_version, bool) or not isinstance(self.policy_version, (int, np.integer)) \
                or not -2**63 <= self.policy_version < 2**63:
            _bad("policy_version", f"expected an int64, got {self.policy_version!r}")
        self.policy_version = int(self.policy_version)
        if not isinstance(self.is_demo, (bool, np.bool_)):
            _bad("is_demo", f"expected a bool, got {self.is_demo!r}")
        self.is_demo = bool(self.is_demo)
        if isinstance(self.priority, bool) or not isinstance(self.priority, (int, float, np.floating, np.integer)) \
                or not math.isfinite(self.priority) or self.priority < 0:
            _bad("priority", f"expected a finite float >= 0, got {self.priority!r}")
        self.priority = float(self.priority)
        for name, dt in ARRAY_FIELDS.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype.str != dt or a.ndim != 1:
                _bad(name, f"expected a 1-D {np.dtype(dt)} array, got "
                           f"{getattr(a, 'dtype', type(a).__name__)} with shape {getattr(a, 'shape', '?')}")
        T = len(self.actions)
        if not 1 <= T <= MAX_STEPS:
            _bad("actions", f"an episode has 1..{MAX_STEPS} decisions, got {T}")
        for name in ("behaviour_logp", "rewards", "oracle_actions"):
            if len(getattr(self, name)) != T:
                _bad(name, f"length {len(getattr(self, name))}, expected T = {T} (the length of actions)")
        if len(self.viewpoints) != T + 1:
            _bad("viewpoints", f"length {len(self.viewpoints)}, expected T + 1 = {T + 1} "
                               "(one per decision plus the final position)")
        if (self.viewpoints < 0).any():
            _bad("viewpoints", f"negative viewpoint index {int(self.viewpoints.min())}")
        if (self.actions == NO_ORACLE).any():
            _bad("actions", f"{NO_ORACLE} is reserved (the 'no oracle label' value)")
        if not np.isfinite(self.behaviour_logp).all() or (self.behaviour_logp > LOGP_TOLERANCE).any():
            _bad("behaviour_logp", "log-probabilities must be finite and <= 0")
        if not np.isfinite(self.rewards).all():
            _bad("rewards", "not finite")
        self._validate_state(T)

    def _validate_state(self, T: int) -> None:
        s, stride = self.recurrent_state, self.state_stride
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)):
            _bad("state_stride", f"expected an int, got {stride!r}")
        self.state_stride = stride = int(stride)
        if s is None:
            if stride != 0:
                _bad("state_stride", f"{stride} without a recurrent_state (use 0)")
            return
        if not 1 <= stride <= MAX_STEPS:
            _bad("state_stride", f"expected 1..{MAX_STEPS} with a recurrent_state, got {stride}")
        if not isinstance(s, np.ndarray) or s.dtype.str != STATE_DTYPE or s.ndim != 2 or s.shape[1] < 1:
            _bad("recurrent_state", f"expected a (K, H) float16 array, got shape {getattr(s, 'shape', '?')}")
        k = -(-T // stride)
        if s.shape[0] != k:
            _bad("recurrent_state", f"{s.shape[0]} rows, expected ceil(T / state_stride) = {k} "
                                    f"(states before decisions 0, {stride}, ...)")
        if not np.isfinite(s).all():
            _bad("recurrent_state", "not finite")

    # --- views ----------------------------------------------------------------------------------------
    @property
    def steps(self) -> int:
        """T, the number of decisions."""
        return len(self.actions)

    def state_at(self, t: int) -> np.ndarray | None:
        """The stored recurrent state before decision ``t`` (a multiple of ``state_stride``), or None."""
        if self.recurrent_state is None:
            return None
        if t % self.state_stride:
            raise ValueError(f"no stored state before decision {t}: states are every {self.state_stride}")
        return self.recurrent_state[t // self.state_stride]

    def __eq__(self, other) -> bool:
        if not isinstance(other, EpisodeRecord):
            return NotImplemented
        scalars = ("episode", "instr_id", "policy_version", "is_demo", "priority", "state_stride")
        if any(getattr(self, k) != getattr(other, k) for k in scalars):
            return False
        if any(not np.array_equal(getattr(self, k), getattr(other, k)) for k in ARRAY_FIELDS):
            return False
        a, b = self.recurrent_state, other.recurrent_state
        return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))

    __hash__ = None

    # --- msgpack --------------------------------------------------------------------------------------
    def to_msgpack(self) -> bytes:
        """One record as a msgpack map (arrays as ``[dtype, shape, bytes]``): the actor -> replay message."""
        import msgpack

        m = {"v": RECORD_VERSION, "episode": self.episode, "instr_id": self.instr_id,
             "policy_version": self.policy_version, "is_demo": self.is_demo, "priority": self.priority}
        for name in ARRAY_FIELDS:
            m[name] = pack_array(getattr(self, name))
        if self.recurrent_state is not None:
            m["recurrent_state"] = pack_array(self.recurrent_state)
            m["state_stride"] = self.state_stride
        return msgpack.packb(m, use_bin_type=True)

    @classmethod
    def from_msgpack(cls, data: bytes) -> "EpisodeRecord":
        """Decode :meth:`to_msgpack`; corrupt input raises a ValueError naming the field."""
        where = "EpisodeRecord: "
        m = loads(data, where)
        if not isinstance(m, dict):
            raise ValueError(f"{where}expected a msgpack map, got {type(m).__name__}")
        if m.get("v") != RECORD_VERSION:
            raise ValueError(f"{where}field 'v': format version {m.get('v')!r}, this code reads {RECORD_VERSION}")
        known = {"v", "episode", "instr_id", "policy_version", "is_demo", "priority", "recurrent_state",
                 "state_stride", *ARRAY_FIELDS}
        extra = sorted(str(k) for k in m if k not in known)
        if extra:
            raise ValueError(f"{where}field {extra[0]!r}: unknown field")
        kw = {"episode": require(m, "episode", int, where), "instr_id": require(m, "instr_id", str, where),
              "policy_version": require(m, "policy_version", int, where),
              "is_demo": require(m, "is_demo", bool, where), "priority": require(m, "priority", (float, int), where)}
        for name, dt in ARRAY_FIELDS.items():
            if name not in m:
                raise ValueError(f"{where}field {name!r}: missing")
            kw[name] = unpack_array(m[name], name, dt, 1, where)
        if "recurrent_state" in m:
            kw["recurrent_state"] = unpack_array(m["recurrent_state"], "recurrent_state", STATE_DTYPE, 2, where)
            kw["state_stride"] = require(m, "state_stride", int, where)
        elif "state_stride" in m:
            raise ValueError(f"{where}field 'state_stride': present without 'recurrent_state'")
        return cls(**kw)

    @classmethod
    def _trusted(cls, **fields) -> "EpisodeRecord":
        """Build without validation, from arrays the replay already checked (the sampling fast path)."""
        rec = cls.__new__(cls)
        rec.__dict__.update(fields)
        return rec


def _bad(field: str, msg: str):
    raise ValueError(f"EpisodeRecord field {field!r}: {msg}")
