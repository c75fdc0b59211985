"""Ambiguity sets around the embedding: the worst-case expectation the DP backs up."""

from kdrc.ambiguity.calibration import RadiusCalibration, bootstrap_radius
from kdrc.ambiguity.sets import (
    AMBIGUITY_SETS,
    AmbiguitySet,
    BoundAmbiguity,
    MMDBall,
    MMDSupport,
    Moment,
    Nominal,
)

__all__ = [
    "AMBIGUITY_SETS",
    "AmbiguitySet",
    "BoundAmbiguity",
    "MMDBall",
    "MMDSupport",
    "Moment",
    "Nominal",
    "RadiusCalibration",
    "bootstrap_radius",
]
