"""The synthetic world's knobs, with defaults sized so the default world generates in a few seconds."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass


class _class_or_instance_method:
    """``SynthConfig.with_scans(n)`` scales the defaults; ``cfg.with_scans(n)`` scales ``cfg``."""

    def __init__(self, fn):
        self.fn = fn
        functools.update_wrapper(self, fn)

    def __get__(self, obj, cls):
        return functools.partial(self.fn, obj if obj is not None else cls())


@dataclass(frozen=True)
class SynthConfig:
    """Configuration of :func:`vlndist.data.synth.generate_world`.

    ========================  =======  ==========================================================
    field                     default  meaning
    ========================  =======  ==========================================================
    train_houses              16       houses of the train and val_seen splits
    extra_train_houses        0        more train / val_seen houses, built after the held-out ones
                                       (so val_unseen and test are the houses of the world without them)
    val_unseen_houses         4        held-out houses of val_unseen
    test_houses               4        held-out houses of test
    train_paths_per_house     60       train paths per train house
    val_seen_paths_per_house  8        val_seen paths per train house (none also in train)
    unseen_paths_per_house    40       paths per val_unseen / test house
    instructions_per_path     3        instructions per path (R2R: 3)
    two_floor_fraction        0.35     chance that a house has two floors joined by stairs
    viewpoint_spacing         2.0      metres between grid viewpoints of a room
    viewpoint_jitter          0.25     uniform jitter (metres, each axis) of grid viewpoints
    camera_height             1.5      camera height above the floor (metres)
    floor_height              3.0      height of a storey (metres)
    min_path_viewpoints       4        shortest gold path, in viewpoints
    max_path_viewpoints       7        longest gold path, in viewpoints
    min_path_m                5.0      shortest gold path, in metres
    max_path_m                25.0     longest gold path, in metres
    door_reach_m              2.5      a viewpoint this close to a doorway sees into the next room
    object_reach_m            4.0      ... the objects of that room this close to it
    doorway_sight_m           0.0      a viewpoint also sees, through a doorway of its room, the objects of
                                       the room behind it this close whose line of sight passes through the
                                       opening (0: off, the door_reach_m rule alone)
    landmark_reach_m          1.8      a stop landmark's footprint lies this close to the goal
    min_box_px                4        views where an object's box is narrower are dropped
    ========================  =======  ==========================================================
    """

    train_houses: int = 16
    extra_train_houses: int = 0
    val_unseen_houses: int = 4
    test_houses: int = 4
    train_paths_per_house: int = 60
    val_seen_paths_per_house: int = 8
    unseen_paths_per_house: int = 40
    instructions_per_path: int = 3
    two_floor_fraction: float = 0.35
    viewpoint_spacing: float = 2.0
    viewpoint_jitter: float = 0.25
    camera_height: float = 1.5
    floor_height: float = 3.0
    min_path_viewpoints: int = 4
    max_path_viewpoints: int = 7
    min_path_m: float = 5.0
    max_path_m: float = 25.0
    door_reach_m: float = 2.5
    object_reach_m: float = 4.0
    doorway_sight_m: float = 0.0
    landmark_reach_m: float = 1.8
    min_box_px: int = 4

    def __post_init__(self):
        def bad(name, why):
            raise ValueError(f"SynthConfig.{name} = {getattr(self, name)!r}: {why}")

        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            want = int if f.type in ("int", int) else float
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (want is int and not isinstance(v, int)):
                bad(f.name, f"must be {'an integer' if want is int else 'a number'}")
        for name in ("train_houses", "val_unseen_houses", "test_houses", "train_paths_per_house",
                     "unseen_paths_per_house", "instructions_per_path"):
            if getattr(self, name) < 1:
                bad(name, "must be at least 1")
        for name in ("val_seen_paths_per_house", "extra_train_houses"):
            if getattr(self, name) < 0:
                bad(name, "must be at least 0")
        if not 0.0 <= self.two_floor_fraction <= 1.0:
            bad("two_floor_fraction", "must lie in [0, 1]")
        if not 1.5 <= self.viewpoint_spacing <= 4.0:
            bad("viewpoint_spacing", "must lie in [1.5, 4.0] metres")
        if not 0.0 <= self.viewpoint_jitter <= 0.4:
            bad("viewpoint_jitter", "must lie in [0, 0.4] metres")
        if not 0.5 <= self.camera_height <= 2.0:
            bad("camera_height", "must lie in [0.5, 2.0] metres")
        if not 2.4 <= self.floor_height <= 5.0:
            bad("floor_height", "must lie in [2.4, 5.0] metres")
        if self.min_path_viewpoints < 2:
            bad("min_path_viewpoints", "must be at least 2")
        if self.max_path_viewpoints < self.min_path_viewpoints:
            bad("max_path_viewpoints", "must be at least min_path_viewpoints")
        if self.min_path_m < 0:
            bad("min_path_m", "must be at least 0")
        if self.max_path_m <= self.min_path_m:
            bad("max_path_m", "must exceed min_path_m")
        for name in ("door_reach_m", "object_reach_m", "landmark_reach_m"):
            if getattr(self, name) <= 0:
                bad(name, "must be positive")
        if self.doorway_sight_m < 0:
            bad("doorway_sight_m", "must be at least 0 (0: off)")
        if not 1 <= self.min_box_px <= 100:
            bad("min_box_px", "must lie in [1, 100] pixels")

    @property
    def houses(self) -> int:
        return self.train_houses + self.extra_train_houses + self.val_unseen_houses + self.test_houses

    @_class_or_instance_method
    def with_scans(self, n: int) -> "SynthConfig":
        """This configuration with ``n`` houses in the default proportions (2/3 train, 1/6 val_unseen,
        1/6 test, at least one each). Call on the class for the defaults: ``SynthConfig.with_scans(6)``."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 3:
            raise ValueError(f"SynthConfig.with_scans: n = {n!r}: need an integer of at least 3 houses "
                             "(one each for train, val_unseen and test)")
        unseen = test = max(1, round(n / 6))
        return dataclasses.replace(self, train_houses=n - unseen - test, val_unseen_houses=unseen,
                                   test_houses=test)
