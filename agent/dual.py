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

  With pid_smooth = s > 0 the P term acts on z_n, a first-order low-pass filter of y_n,
      z_n^{t+1} = s z_n^t + (1 - s) y_n^{t+1},
  instead of y_n itself (s = 0: z_n = y_n). The tracker's round-to-round noise, and the
  agents' disagreement on it, which consensus leaves fresh each round, are averaged over about
  1 / (1 - s) rounds, so that a gain Kp that damps the slow primal-dual swing no longer turns
  lambda_eff into a switch. The filter is local: nothing more is gossiped. (Stooke et al.
  filter the derivative input of their PID Lagrangian the same way; the P filter here follows
  the same reasoning, for the noise of a distributed tracker.)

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
    smooth: float = 0.0  # the P term's filter of y_n: z <- smooth z + (1 - smooth) y

    @staticmethod
    def from_config(cfg) -> "DualRule":
        if cfg.dual == "paper":
            return DualRule("paper", cfg.lambda_max)
        return DualRule("pid", cfg.lambda_max, cfg.pid_kp, cfg.pid_kd, cfg.pid_margin,
                        cfg.pid_i_margin, cfg.pid_smooth)

    def lagrangian_multiplier(self, state, b: np.ndarray) -> np.ndarray:
        """The multiplier of step 1 from ``state`` (agent/rule.py's State): lambda_n^t (paper)
        or lambda_eff (pid), whose P term acts on the filtered tracker z_n^t."""
        if self.kind == "paper":
            return state.multiplier
        eff = state.multiplier + self.kp * (state.tracker_smooth - (b - self.margin))
        if self.kd:
            eff = eff + self.kd * (state.tracker - state.tracker_prev)
        return np.clip(eff, 0.0, self.lambda_max)  # P_Lambda

    def smoothing_step(self, smoothed: np.ndarray, tracker: np.ndarray) -> np.ndarray:
        """z^{t+1} = smooth z^t + (1 - smooth) y^{t+1}; y^{t+1} itself, bit for bit, when the
        filter is off."""
        if not self.smooth:
            return tracker
        return self.smooth * smoothed + (1.0 - self.smooth) * tracker

    def integral_step(self, mixed: np.ndarray, gamma: float, constraint_avg_before: np.ndarray,
                      b: np.ndarray) -> np.ndarray:
        """Step 11, second line: P_Lambda[mixed + gamma_t (G_n^t - b)] (pid: b - i_margin)."""
        target = b if self.kind == "paper" else b - self.i_margin
        return np.clip(mixed + gamma * (constraint_avg_before - target), 0.0, self.lambda_max)


def tracking_step(mixed_tracker: np.ndarray, constraint_avg_after: np.ndarray,
                  constraint_avg_before: np.ndarray) -> np.ndarray:
    """Dynamic average consensus: y_n^{t+1} = sum_j xi_nj y_j^t + G_n^{t+1} - G_n^t."""
    return mixed_tracker + (constraint_avg_after - constraint_avg_before)
