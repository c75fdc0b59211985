"""All built-in ambiguity sets in one namespace (each is defined in its own module)."""

from kdrc.ambiguity import (
    AMBIGUITY_SETS,
    AmbiguitySet,
    BoundAmbiguity,
    MMDBall,
    MMDSupport,
    Moment,
    Nominal,
    WorstCase,
)

__all__ = [
    "AMBIGUITY_SETS",
    "AmbiguitySet",
    "BoundAmbiguity",
    "MMDBall",
    "MMDSupport",
    "Moment",
    "Nominal",
    "WorstCase",
]
