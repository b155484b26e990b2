"""The algorithms a config phase may name (``algo:``), and the auxiliary losses a policy's config turns on.

A new algorithm is one module with one :class:`~vlndist.algos.base.Algorithm` subclass and one entry here
(or, from outside the package, one :func:`register` call before the config is loaded)."""

from __future__ import annotations

from .base import Algorithm
from .bc import BC
from .contrastive import Contrastive
from .dagger import DAgger
from .elbo import ELBOTerm
from .on_track import OnTrackTerm
from .reinforce import REINFORCE
from .sac_discrete import SACDiscrete

ALGORITHMS: dict[str, type[Algorithm]] = {
    "bc": BC,
    "dagger": DAgger,
    "reinforce": REINFORCE,
    "sac": SACDiscrete,
    "contrastive": Contrastive,
}

AUXILIARIES = (ELBOTerm, OnTrackTerm)


def register(cls: type[Algorithm]) -> type[Algorithm]:
    """Add ``cls`` under ``cls.name`` (usable as a decorator); a name already taken by another class is an error."""
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)) or not cls.name:
        raise ValueError(f"register: {cls!r} is not an Algorithm subclass with a name")
    if ALGORITHMS.get(cls.name, cls) is not cls:
        raise ValueError(f"register: algorithm name {cls.name!r} is taken by {ALGORITHMS[cls.name].__name__}")
    ALGORITHMS[cls.name] = cls
    return cls


def unregister(name: str) -> None:
    ALGORITHMS.pop(name, None)


def algorithm(name: str) -> type[Algorithm]:
    """The class registered as ``name``; a ValueError listing the known names otherwise."""
    try:
        return ALGORITHMS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown algorithm {name!r}; expected one of {', '.join(ALGORITHMS)}") from None


def names() -> tuple[str, ...]:
    return tuple(ALGORITHMS)


def auxiliary_terms(policy) -> list:
    """The auxiliary losses ``policy``'s config turns on (the AVAST ELBO, on-track prediction)."""
    return [term() for term in AUXILIARIES if term.applies(policy)]
