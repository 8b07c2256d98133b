"""Q = 100 * Gamma(components): the normalised PDMS composition with the config's weights.

Gamma = prod(multiplicative components) * sum(w_k c_k) / sum(w_k); by default
NC * DAC * DDC * (5 EP + 5 TTC + 2 Comf) / 12. Works on numpy arrays and torch tensors alike (only
indexing, products and sums), components last: [..., 6] in the order models.config.COMPONENTS.
"""
from __future__ import annotations

from models.config import COMPONENTS, GammaConfig


def q_value(components, gamma: GammaConfig):
    """[..., 6] predicted or true components in [0, 1] -> Q [...] on the 100-point scale."""
    if components.shape[-1] != len(COMPONENTS):
        raise ValueError(f"components must end in {len(COMPONENTS)} values {COMPONENTS}, "
                         f"got shape {tuple(components.shape)}")
    index = {name: i for i, name in enumerate(COMPONENTS)}
    unknown = [n for n in (*gamma.multiplicative, *(n for n, _ in gamma.weighted)) if n not in index]
    if unknown:
        raise ValueError(f"gamma weights name unknown component(s) {unknown}; known: {COMPONENTS}")
    total_weight = sum(float(w) for _, w in gamma.weighted)
    if total_weight <= 0:
        raise ValueError("gamma weighted components must have a positive total weight")
    weighted = sum(float(w) * components[..., index[n]] for n, w in gamma.weighted) / total_weight
    product = 1.0
    for name in gamma.multiplicative:
        product = product * components[..., index[name]]
    return 100.0 * product * weighted
