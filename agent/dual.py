"""The dual: how agent n's multiplier is stepped and which multiplier its Lagrangian uses.

Two rules, chosen by the config key ``dual``:

- ``"paper"``: the seed's projected, gossiped dual ascent (SPEC 2, step 11):
  lambda_n^{t+1} = P_Lambda[ sum_j xi_nj lambda_j^t + gamma_t (G_n^t - b) ], and step 1 uses
  lambda_n^t itself.
- ``"pid"``: a PID Lagrangian (Stooke, Achiam and Abbeel, "Responsive Safety in Reinforcement
  Learning by PID Lagrangian Methods", ICML 2020) in a distributed form. The paper's step above is
  the integral term (against b - pid_i_margin). The proportional and derivative terms act on
  y_n, agent n's tracking estimate of the network-average constraint estimate, kept by dynamic
  average consensus and gossiped with w~ and lambda:
      y_n^{t+1} = sum_j xi_nj y_j^t + G_n^{t+1} - G_n^t,     y_n^0 = G_n^0 = 0,
  so that mean_n y_n = mean_n G_n whenever the weights are doubly stochastic. Step 1 uses
      lambda_eff = P_Lambda[ lambda_n^t + Kp (y_n^t - (b - pid_margin)) + Kd (y_n^t - y_n^{t-1}) ].
  With Kp = Kd = 0 and no margins it is the paper's rule.

Every quantity stays local: agent n sees its own costs, and only its neighbours' gossiped
lambda_j and y_j. Nothing here is given J* or lambda*.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

@dataclass(frozen=True)
class DualRule:
    kind: str  # "paper" or "pid"
    lambda_max: float  # Lambda = [0, lambda_max]^K
    kp: float = 0.0  # proportional gain on y_n - (b - margin)
    kd: float = 0.0  # derivative gain on y_n^t - y_n^{t-1}
    margin: float = 0.0  # the P and D terms aim at b - margin
    i_margin: float = 0.0  # the integral term aims at b - i_margin

    @staticmethod
    def from_config(cfg) -> "DualRule":
        if cfg.dual == "paper":
            return DualRule("paper", cfg.lambda_max)
        return DualRule("pid", cfg.lambda_max, cfg.pid_kp, cfg.pid_kd, cfg.pid_margin,
                        cfg.pid_i_margin)

    def lagrangian_multiplier(self, multiplier: np.ndarray, tracker: np.ndarray,
                              tracker_prev: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The multiplier of step 1: lambda_n^t (paper) or lambda_eff (pid)."""
        if self.kind == "paper":
            return multiplier
        eff = multiplier + self.kp * (tracker - (b - self.margin))
        if self.kd:
            eff = eff + self.kd * (tracker - tracker_prev)
        return np.clip(eff, 0.0, self.lambda_max)  # P_Lambda

    def integral_step(self, mixed: np.ndarray, gamma: float, constraint_avg_before: np.ndarray,
                      b: np.ndarray) -> np.ndarray:
        """Step 11, second line: P_Lambda[mixed + gamma_t (G_n^t - b)] (pid: b - i_margin)."""
        target = b if self.kind == "paper" else b - self.i_margin
        return np.clip(mixed + gamma * (constraint_avg_before - target), 0.0, self.lambda_max)


def tracking_step(mixed_tracker: np.ndarray, constraint_avg_after: np.ndarray,
                  constraint_avg_before: np.ndarray) -> np.ndarray:
    """Dynamic average consensus: y_n^{t+1} = sum_j xi_nj y_j^t + G_n^{t+1} - G_n^t."""
    return mixed_tracker + (constraint_avg_after - constraint_avg_before)
