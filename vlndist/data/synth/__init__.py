"""A synthetic world in the real Room-to-Room layout, so vlndist runs with no downloads.

``generate_world(out_dir, config, seed)`` writes houses (typed rooms, doorways, stairs), navigation graphs,
REVERIE-style object boxes for the 36 views of every viewpoint, and R2R episodes with templated
instructions, in exactly the formats of the real data (see docs/SYNTHETIC_WORLD.md). The generator's own
metadata goes to ``world.json``; nothing else needs it.

Modules: ``config`` (SynthConfig), ``layout`` (houses, viewpoints, edges), ``objects`` (placement and
projection), ``routes`` (gold paths), ``language`` (instructions), ``writer`` (files), ``generate`` (the
pipeline), ``stats`` (statistics of any R2R-format directory).
"""

from .config import SynthConfig
from .generate import generate_world
from .stats import world_statistics

__all__ = ["SynthConfig", "generate_world", "world_statistics"]
