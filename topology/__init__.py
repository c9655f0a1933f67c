"""Topology: membership and time-varying consensus weights (SPEC section 6)."""

from .weights import (
    GENERATOR_NAMES,
    Complete,
    ErdosRenyiMetropolis,
    PairwiseGossip,
    Ring,
    WeightError,
    WeightGenerator,
    check_doubly_stochastic,
    estimate_rho,
    make_generator,
    metropolis_weights,
    neighbours,
)

__all__ = [
    "GENERATOR_NAMES",
    "Complete",
    "ErdosRenyiMetropolis",
    "PairwiseGossip",
    "Ring",
    "WeightError",
    "WeightGenerator",
    "check_doubly_stochastic",
    "estimate_rho",
    "make_generator",
    "metropolis_weights",
    "neighbours",
]
