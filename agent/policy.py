"""Policy parameterizations pi_theta_n(a | s) over the actor features psi_n(s, a).

The paper's analysis holds for any parameterized policy with a compact parameter set and a
smooth log-likelihood ("General Parameterization"); its experiment uses the linear softmax.
Two are here, chosen by the config key ``policy``; both are array code over a leading agent
axis (N agents at once, or N = 1 in an agent process) and give the exact gradient of log pi:

- ``linear_softmax`` (the paper's, the default): pi(a|s) proportional to exp(theta . psi(s, a)),
  theta in R^d, d = actor_dim, started at 0 (the uniform policy).
- ``mlp_softmax``: one hidden layer of H tanh units scores every action,
  z(s, a) = u . tanh(W psi(s, a) + c), pi(a|s) proportional to exp z(s, a), with theta =
  (W, c, u) of H (d + 2) numbers. W starts at LeCun normal (std mlp_init / sqrt(d); LeCun,
  Bottou, Orr and Mueller, "Efficient BackProp", 1998), c and u at 0: the policy starts uniform,
  as the linear one does, and grad_u log pi is not zero, so the symmetry is broken.

P_Theta, the projection of step 10, is the box [-theta_max, theta_max] on every parameter for
both: for the MLP a box per layer with one bound. A box keeps Theta compact, as the analysis
asks, and its projection is a clip coordinate by coordinate; a norm ball would couple the
layers' scales and need a choice of norm that nothing in the method suggests.

Agents whose action sets are smaller than the game's n_actions (``environment.game.action_counts``)
get a mask: the logits of actions outside an agent's set are -inf, so pi gives them exactly 0,
their features drop out of E_pi psi, and ``sample`` never picks them (``last``, each agent's
largest action). Without such agents there is no mask and no extra arithmetic.

What a policy must provide (``Policy``): its parameter count, its initial parameters for an
agent id, ``forward`` (pi for every agent, plus what ``score`` reuses), ``score`` (the gradient
of log pi at each agent's own action) and ``tables`` (pi of every state, for exact evaluation).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from runtime.seeds import ROLE_POLICY, role_rng

_add, _max = np.add.reduce, np.maximum.reduce


def pick(a: np.ndarray, own) -> np.ndarray:
    """Each agent's row at its own action: a (..., A, ...) and own (...) -> a[..., own, ...]."""
    if isinstance(own, (int, np.integer)):
        return a[own]
    return a[np.arange(len(own)), own]

POLICIES = ("linear_softmax", "mlp_softmax")


class Policy(Protocol):
    name: str
    n_params: int
    valid: np.ndarray | None  # (N, A) or (A,) bool: the actions in each agent's set; None: all
    last: np.ndarray | int | None  # each agent's largest action, for ``rule.sample``

    def initial(self, agent_ids, seed: int) -> np.ndarray:
        """theta of each agent id, (N, n_params)."""

    def forward(self, theta: np.ndarray, psi: np.ndarray):
            """theta (N, P), psi (N, A, d) -> (pi (N, A), cache for ``score``); the agent axis
        may be absent (one agent)."""

    def score(self, theta: np.ndarray, psi: np.ndarray, pi: np.ndarray, cache,
              own: np.ndarray) -> np.ndarray:
        """grad_theta log pi(own_n | s) of every agent, (N, P)."""

    def tables(self, theta: np.ndarray, actor_table: np.ndarray) -> np.ndarray:
        """pi_theta_n(.|s) of every agent and state: actor_table (N, S, A, d) -> (N, S, A)."""


def _softmax(z: np.ndarray) -> np.ndarray:
    """Row-wise softmax over the last axis, stable for huge logits."""
    z = np.exp(z - _max(z, axis=-1, keepdims=True))
    return z / _add(z, axis=-1, keepdims=True)


class _Masked:
    """The action mask of agents with action sets of their own sizes (module docstring)."""

    valid = None
    last = None

    def restrict(self, counts, n_actions: int) -> "_Masked":
        """Mask the actions beyond ``counts`` (one count per agent, or one int for an agent
        process's single agent); counts of n_actions everywhere leave no mask."""
        c = np.asarray(counts)
        if np.all(c == n_actions):
            return self
        self.valid = np.arange(n_actions) < c[..., None]
        self.last = c - 1 if c.ndim else int(c) - 1
        return self

    def _masked(self, z: np.ndarray, per_state: bool = False) -> np.ndarray:
        if self.valid is None:
            return z
        v = self.valid[:, None, :] if per_state and self.valid.ndim == 2 else self.valid
        return np.where(v, z, -np.inf)


class LinearSoftmax(_Masked):
    """The paper's policy: logits theta . psi(s, a)."""

    name = "linear_softmax"

    def __init__(self, actor_dim: int):
        self.actor_dim = self.n_params = int(actor_dim)

    def initial(self, agent_ids, seed: int) -> np.ndarray:
        return np.zeros((len(agent_ids), self.n_params))

    def forward(self, theta, psi):
        return _softmax(self._masked(np.matmul(psi, theta[..., None])[..., 0])), None

    def score(self, theta, psi, pi, cache, own):
        return pick(psi, own) - np.matmul(pi[..., None, :], psi)[..., 0, :]  # psi - E_pi psi

    def tables(self, theta, actor_table):
        n, S, A, d = actor_table.shape
        z = np.matmul(actor_table.reshape(n, S * A, d), theta[:, :, None]).reshape(n, S, A)
        return _softmax(self._masked(z, per_state=True))


class MlpSoftmax(_Masked):
    """Logits u . tanh(W psi(s, a) + c): one hidden layer of ``hidden`` tanh units."""

    name = "mlp_softmax"

    def __init__(self, actor_dim: int, hidden: int, init_scale: float):
        self.actor_dim, self.hidden, self.init_scale = int(actor_dim), int(hidden), init_scale
        self.n_params = self.hidden * (self.actor_dim + 2)

    def _split(self, theta):
        h, d = self.hidden, self.actor_dim
        lead = theta.shape[:-1]
        return (theta[..., :h * d].reshape(lead + (h, d)), theta[..., h * d:h * (d + 1)],
                theta[..., h * (d + 1):])

    def initial(self, agent_ids, seed: int) -> np.ndarray:
        out = np.zeros((len(agent_ids), self.n_params))
        std = self.init_scale / np.sqrt(self.actor_dim)
        for row, n in enumerate(agent_ids):  # each agent's own stream: the same on every engine
            out[row, :self.hidden * self.actor_dim] = \
                role_rng(seed, ROLE_POLICY, int(n)).normal(0.0, std, self.hidden * self.actor_dim)
        return out

    def forward(self, theta, psi):
        W, c, u = self._split(theta)
        h = np.tanh(np.matmul(psi, np.swapaxes(W, -1, -2)) + c[..., None, :])  # (N, A, H)
        return _softmax(self._masked(np.matmul(h, u[..., None])[..., 0])), h

    def score(self, theta, psi, pi, h, own):
        _W, _c, u = self._split(theta)
        gz = u[..., None, :] * (1.0 - h * h)  # dz_a / d(pre-activation), (N, A, H)
        p = pi[..., None, :]
        g_u = pick(h, own) - np.matmul(p, h)[..., 0, :]
        g_c = pick(gz, own) - np.matmul(p, gz)[..., 0, :]
        # dz_a/dW = gz_a (x) psi_a; minus its mean under pi
        g_w = pick(gz, own)[..., :, None] * pick(psi, own)[..., None, :] \
            - np.matmul(np.swapaxes(pi[..., :, None] * gz, -1, -2), psi)
        lead = theta.shape[:-1]
        return np.concatenate((g_w.reshape(lead + (-1,)), g_c, g_u), axis=-1)

    def tables(self, theta, actor_table):
        n, S, A, d = actor_table.shape
        W, c, u = self._split(theta)
        h = np.tanh(np.matmul(actor_table.reshape(n, S * A, d), W.transpose(0, 2, 1))
                    + c[:, None, :])
        return _softmax(self._masked(np.matmul(h, u[:, :, None])[:, :, 0].reshape(n, S, A),
                                     per_state=True))


def policy_from_config(cfg, actor_dim: int, counts=None, n_actions: int = 0) -> Policy:
    """The parameterization of a run's config over ``actor_dim`` actor features; ``counts``:
    the agents' numbers of actions where they differ from the game's ``n_actions``."""
    if cfg.policy == "mlp_softmax":
        policy = MlpSoftmax(actor_dim, cfg.mlp_hidden, cfg.mlp_init)
    else:
        policy = LinearSoftmax(actor_dim)
    return policy if counts is None else policy.restrict(counts, n_actions)
