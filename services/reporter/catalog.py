"""Which known object is in the gripper: the paper's motivating question, a full can or an empty one.

Each catalog object is a hypothesis m ~ N(mass_kg, tolerance_kg²); the estimate m̂ ~ N(m, σ²). With
equal priors, plus an ``unknown`` hypothesis whose mass is uniform over [0, max_payload_kg], Bayes
gives each a posterior probability; the best object is named when it is the most probable and
above ``min_probability``, otherwise the answer is ``unknown``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

UNKNOWN = "unknown"


class CatalogObject(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str = Field(min_length=1, max_length=64, description="Object name, as reported.")
    mass_kg: float = Field(ge=0, le=100, description="Its nominal mass, kg.")
    tolerance_kg: float = Field(gt=0, le=100, description="How much one such object varies (1σ), kg.")


DEFAULT_CATALOG = [
    CatalogObject(name="full can", mass_kg=0.35, tolerance_kg=0.015),
    CatalogObject(name="empty can", mass_kg=0.015, tolerance_kg=0.005),
    CatalogObject(name="juice box 250 ml", mass_kg=0.26, tolerance_kg=0.012),
    CatalogObject(name="tetra pack 1 l", mass_kg=1.03, tolerance_kg=0.03),
]
"""A 330 ml can full (~350 g) and empty (~15 g), a 250 ml juice box, a 1 l tetra pack."""


@dataclass(frozen=True)
class Match:
    name: str
    probability: float


def best_match(mass_kg: float, std_kg: float, catalog: list[CatalogObject], max_payload_kg: float,
               min_probability: float = 0.5) -> Match:
    """The most probable catalog object for an estimate ``mass_kg`` ± ``std_kg``, or ``unknown``."""
    if not catalog:
        return Match(UNKNOWN, 1.0)
    std = max(std_kg, 1e-4) if math.isfinite(std_kg) else max_payload_kg
    likelihoods = []
    for item in catalog:
        spread = math.hypot(std, item.tolerance_kg)
        z = (mass_kg - item.mass_kg) / spread
        likelihoods.append(math.exp(-0.5 * z * z) / (spread * math.sqrt(2 * math.pi)))
    unknown = 1.0 / max_payload_kg if 0.0 <= mass_kg <= max_payload_kg else 0.0
    total = sum(likelihoods) + unknown
    if total <= 0.0:
        return Match(UNKNOWN, 1.0)
    best = max(range(len(catalog)), key=likelihoods.__getitem__)
    probability = likelihoods[best] / total
    if probability < min_probability:
        return Match(UNKNOWN, unknown / total)
    return Match(catalog[best].name, probability)
