"""How much of the signal the actor needs can each critic feature set carry? (docs/results.md)

For the 5-agent game, sample (state, joint action) pairs uniformly, take the one-round
Lagrangian cost l(s, a) = c_bar + lambda (g_bar - b) (the part of Q that the advantage of the
first rounds is made of), fit it by least squares with the 20 random "paper" features and with the
30 "structured" ones, and report

- R^2 of the fit of l itself, and
- the correlation between the true per-agent advantage l(s, a) - mean_{a'} l(s, (a', a_-n)) and
  the advantage computed from the fitted critic (what step 8 of the algorithm would use).

Also prints the paper step sizes beta_t at a few rounds and their sums (how far theta can move).

    python3 -m lab.prototypes.feature_capacity [--samples 20000] [--lam 0,12.33]
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--lam", default="0,12.33")
    args = ap.parse_args(argv)
    from environment.cournot import Cournot

    n, rng = 5, np.random.default_rng(0)
    games = {f: Cournot(n, features=f) for f in ("paper", "structured")}
    g0 = games["paper"]
    m = np.array([g0.m_of(i) for i in range(n)])
    ids = tuple(range(n))
    S = rng.integers(10, size=args.samples)
    A = rng.integers(10, size=(args.samples, n))

    def lag(s, acts, lam):
        q = acts.sum(axis=-1) / 9.0
        x = n - g0.state_values[s] * q
        c_bar = -(x - g0.h) * q / n
        g_bar = m.mean() * x
        return c_bar + lam * (g_bar - g0.b[0])

    print(f"{args.samples} uniform (s, a) samples, 5 agents")
    for lam in (float(x) for x in args.lam.split(",")):
        y = lag(S, A, lam)
        for name, game in games.items():
            X = np.stack([game.critic_features(int(s), ids, tuple(int(v) for v in a))
                          for s, a in zip(S, A)])
            w, *_ = np.linalg.lstsq(X, y, rcond=None)
            r2 = 1 - np.sum((X @ w - y) ** 2) / np.sum((y - y.mean()) ** 2)
            true_adv, fit_adv = [], []
            for k in range(min(args.samples, 3000)):
                s, a = int(S[k]), A[k]
                agent = k % n
                alts = game.critic_features_alternatives(s, ids, tuple(int(v) for v in a), agent)
                acts = np.repeat(a[None, :], 10, axis=0)
                acts[:, agent] = np.arange(10)
                ly = lag(np.full(10, s), acts, lam)
                true_adv.append(ly[a[agent]] - ly.mean())
                qa = alts @ w
                fit_adv.append(qa[a[agent]] - qa.mean())
            corr = np.corrcoef(true_adv, fit_adv)[0, 1]
            print(f"lambda = {lam:6.2f}  {name:10s} features: R^2 of l = {r2:.3f}, "
                  f"corr(true advantage, critic advantage) = {corr:+.3f}, "
                  f"std of true advantage = {np.std(true_adv):.3f}")
    print("paper step sizes beta_t = (t + 1)^-0.75:")
    for t in (10**3, 10**4, 10**5, 10**6):
        total = sum((k + 1) ** -0.75 for k in range(0, t, max(1, t // 100000))) * max(1, t // 100000)
        print(f"  t = {t:>8,}: beta_t = {(t + 1) ** -0.75:.2e}, sum_{{k<t}} beta_k ~ {total:,.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
