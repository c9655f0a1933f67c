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
    generator_from_config,
    make_generator,
    metropolis_weights,
    neighbours,
    rho_of_config,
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
    "generator_from_config",
    "make_generator",
    "metropolis_weights",
    "neighbours",
    "rho_of_config",
]
