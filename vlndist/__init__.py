"""vlndist: distributed actor-learner RL for vision-and-language navigation on graph environments."""

__version__ = "0.1.0"
