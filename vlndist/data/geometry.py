"""Simulator geometry: the 36 discretised views of a panorama, headings, candidate angle features.

Conventions (Matterport3D simulator, as used by R2R / R2R-EnvDrop):
- 36 views per viewpoint; view ``ix`` looks at heading ``(ix % 12) * 30`` degrees and elevation
  ``(ix // 12 - 1) * 30`` degrees (three rows: down, level, up).
- Heading 0 faces +y and grows turning right (clockwise seen from above): ``heading = atan2(dx, dy)``.
- Elevation is positive looking up: ``elevation = atan2(dz, hypot(dx, dy))``.
- A candidate's angle feature is ``(sin h, cos h, sin e, cos e)`` tiled to ``ANGLE_FEAT_SIZE`` values,
  with ``h`` the heading relative to the agent's heading and ``e`` the elevation.
"""

from __future__ import annotations

import math

import numpy as np

NUM_VIEWS = 36
HEADING_BINS = 12
VIEW_ANGLE = math.pi / 6  # 30 degrees between adjacent views
ANGLE_FEAT_SIZE = 128
IMAGE_W, IMAGE_H = 640, 480
VFOV = math.radians(60.0)


def wrap_angle(a):
    """Wrap angles (scalar or array) to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def view_heading(ix) -> np.ndarray:
    """Absolute heading (radians) of view index ``ix`` (scalar or array)."""
    return (np.asarray(ix) % HEADING_BINS) * VIEW_ANGLE


def view_elevation(ix) -> np.ndarray:
    """Elevation (radians) of view index ``ix`` (scalar or array)."""
    return (np.asarray(ix) // HEADING_BINS - 1) * VIEW_ANGLE


def heading_elevation(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Absolute heading and elevation of the direction from ``src`` to ``dst`` (..., 3) positions."""
    d = np.asarray(dst, dtype=np.float64) - np.asarray(src, dtype=np.float64)
    heading = np.arctan2(d[..., 0], d[..., 1]) % (2 * math.pi)
    elevation = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    return heading, elevation


def nearest_view(heading, elevation) -> np.ndarray:
    """Index of the view whose centre is nearest to (heading, elevation): nearest heading column and
    nearest elevation row (the two are independent, so this minimises the angular offset)."""
    col = np.rint(np.asarray(heading) / VIEW_ANGLE).astype(np.int64) % HEADING_BINS
    row = np.clip(np.rint(np.asarray(elevation) / VIEW_ANGLE).astype(np.int64) + 1, 0, 2)
    return row * HEADING_BINS + col


def view_offset(heading, elevation, ix) -> np.ndarray:
    """Angular offset sqrt(dh^2 + de^2) of a direction from the centre of view ``ix``."""
    dh = wrap_angle(np.asarray(heading) - view_heading(ix))
    de = np.asarray(elevation) - view_elevation(ix)
    return np.hypot(dh, de)


def angle_feature(heading, elevation, size: int = ANGLE_FEAT_SIZE) -> np.ndarray:
    """(sin h, cos h, sin e, cos e) tiled to ``size`` values; broadcasts over leading dims."""
    if size % 4:
        raise ValueError(f"angle feature size must be a multiple of 4, got {size}")
    h = np.asarray(heading, dtype=np.float32)
    e = np.asarray(elevation, dtype=np.float32)
    base = np.stack([np.sin(h), np.cos(h), np.sin(e), np.cos(e)], axis=-1)
    return np.tile(base, (1,) * (base.ndim - 1) + (size // 4,)).astype(np.float32)


def view_angle_features(agent_heading: float = 0.0, size: int = ANGLE_FEAT_SIZE) -> np.ndarray:
    """Angle features (36, size) of the 36 views relative to the agent's heading."""
    ix = np.arange(NUM_VIEWS)
    return angle_feature(view_heading(ix) - agent_heading, view_elevation(ix), size)
