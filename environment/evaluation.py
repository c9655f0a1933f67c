"""The yardsticks of a run (SPEC 4 and 5): the LP bound J* and the optimal multiplier lambda*.

They judge runs and never feed them. ``bound`` is solved once per run, by whoever starts it, and
handed to what needs it (the recorder's summary, the run's header line).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.config import Config, ConfigError, check_lambda_max


@dataclass(frozen=True)
class Bound:
    j_star: float  # J*, the value of the LP over occupancy measures
    lambda_star: np.ndarray  # the LP's dual value of each constraint (K,)

    def as_tuple(self) -> tuple[float, np.ndarray]:
        return self.j_star, self.lambda_star


def lp_bound(game) -> Bound:
    """The LP bound of ``game``'s full market; a ConfigError that says what to change when the
    game has none (infeasible, or data that overflow)."""
    try:
        j_star, lam_star = game.lp_bound()
    except RuntimeError as exc:
        raise ConfigError(f"this game has no LP bound: {exc}") from None
    return Bound(float(j_star), np.atleast_1d(np.asarray(lam_star, dtype=float)))


def run_bound(cfg: Config, game) -> Bound:
    """The bound of a run about to start, refusing a lambda_max below what the game needs."""
    bound = lp_bound(game)
    check_lambda_max(cfg, bound.lambda_star)
    return bound
