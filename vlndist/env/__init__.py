"""vlndist.env: navigation-graph environments and their per-episode state (e.g. the trajectory tree)."""
