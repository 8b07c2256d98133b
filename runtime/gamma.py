"""Q from the scorer's components with the manifest's Gamma weights (numpy only).

Q = 100 * prod(c_k for k in multiplicative) * sum(w_k * c_k) / sum(w_k), components in the order
`nc, dac, ddc, ttc, ep, comf` (models.config.COMPONENTS). Computed in float64 from the float32 components.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

COMPONENTS = ("nc", "dac", "ddc", "ttc", "ep", "comf")


@dataclass(frozen=True)
class Gamma:
    multiplicative: tuple[str, ...]
    weighted: tuple[tuple[str, float], ...]

    @classmethod
    def from_manifest(cls, gamma: Mapping) -> "Gamma":
        return cls(tuple(gamma["multiplicative"]), tuple((str(k), float(w)) for k, w in gamma["weighted"]))

    def q(self, components: Sequence[float] | np.ndarray) -> float:
        """Q in points [0, 100] for one components vector [6]."""
        c = np.asarray(components, dtype=np.float64).reshape(len(COMPONENTS))
        index = {name: i for i, name in enumerate(COMPONENTS)}
        product = 1.0
        for name in self.multiplicative:
            product *= c[index[name]]
        total_w = sum(w for _, w in self.weighted)
        mixed = sum(w * c[index[name]] for name, w in self.weighted) / total_w if total_w else 1.0
        return float(100.0 * product * mixed)
