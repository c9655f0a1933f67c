"""metrics.csv: the one writer of it, for every engine (the recorder role and the fast path).

One row per logged round: ``round``, ``live``, ``lambda_<n>`` for every id the run can hand out
(``lambda_<n>_<k>`` with several constraints), ``lambda_mean``, ``lambda_spread``,
``critic_disagreement``, and at evaluation rounds the exact ``J`` and ``G``. No wall-clock value:
two runs with the same seed write the same bytes. Each row is one write of a whole line, so a
crash leaves whole rows.
"""

from __future__ import annotations

import os
import re

import numpy as np

_MULTIPLIER = re.compile(r"lambda_(\d+)(?:_(\d+))?", re.ASCII)


def critic_disagreement(critics: np.ndarray) -> float:
    """sqrt(mean_n ||w_n - w_bar||^2): how far the critics are from consensus."""
    critics = np.asarray(critics, dtype=float)
    return float(np.sqrt(np.mean(np.sum((critics - critics.mean(axis=0)) ** 2, axis=1))))


def multiplier_spread(multipliers: np.ndarray) -> float:
    """max_n lambda_n - min_n lambda_n, the largest over constraints."""
    multipliers = np.asarray(multipliers, dtype=float)
    return float(np.max(multipliers.max(axis=0) - multipliers.min(axis=0)))


def fmt(x) -> str:
    return "" if x is None else repr(float(x))


def multiplier_columns(names, effective: bool = False) -> dict[tuple[int, int], str]:
    """The per-agent multiplier columns among ``names`` (a header, or the keys of columns read
    back), as {(agent n, constraint k): name}: ``lambda_<n>`` (one constraint, k = 0) or
    ``lambda_<n>_<k>``; with ``effective``, the ``eff_`` columns of the same form instead."""
    prefix = "eff_" if effective else ""
    out = {}
    for name in names:
        if not name.startswith(prefix):
            continue
        m = _MULTIPLIER.fullmatch(name[len(prefix):])
        if m is not None:
            out[(int(m.group(1)), int(m.group(2) or 0))] = name
    return out


def agents_listed(header: list[str], rows: list[list[str]]) -> list[set[int]]:
    """For each row of metrics.csv (``header``'s columns), the agents with a multiplier in it."""
    at = {name: i for i, name in enumerate(header)}
    cells = [(n, at[name]) for (n, _k), name in multiplier_columns(header).items()]
    return [{n for n, i in cells if i < len(row) and row[i] != ""} for row in rows]


class MetricsFile:
    """``out_dir``/metrics.csv, opened afresh (or with ``resume`` continued where a recorder
    that died left it); ``final`` holds the last row's values (and the policies, at an
    evaluation row written by this process) for the run's summary."""

    def __init__(self, out_dir: str, max_agents: int, n_constraints: int, resume: bool = False,
                 effective: bool = False):
        self.max_agents, self.K = max_agents, n_constraints
        if self.K == 1:
            lam_cols = [f"lambda_{n}" for n in range(max_agents)]
            g = ["G"]
        else:
            lam_cols = [f"lambda_{n}_{k}" for n in range(max_agents) for k in range(self.K)]
            g = [f"G_{k}" for k in range(self.K)]
        self.header = ["round", "live", *lam_cols, "lambda_mean", "lambda_spread",
                       "critic_disagreement", "J", *g]
        # with a dual rule whose step 1 uses another multiplier than the gossiped one (the
        # PID's): each agent's effective multiplier and their spread, after the rest
        self.effective = effective
        if effective:
            self.header += ["eff_" + c for c in lam_cols] + ["eff_lambda_spread"]
        os.makedirs(out_dir, exist_ok=True)
        path = os.path.join(out_dir, "metrics.csv")
        self.last_row = -1
        self.rows_written = 0
        self.final: dict | None = None
        self._fd = None
        if resume:
            self._resume(path)
            return
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.write(self._fd, (",".join(self.header) + "\n").encode())

    def _resume(self, path: str) -> None:
        """Continue ``path``: its whole rows stay, a torn last line goes. ValueError if it is
        not this run's file."""
        try:
            with open(path, "rb") as fh:
                data = fh.read()
        except OSError as exc:
            raise ValueError(f"cannot resume {path}: {exc.strerror}") from None
        whole = data[:data.rfind(b"\n") + 1]
        lines = whole.decode(errors="replace").splitlines()
        if not lines or lines[0] != ",".join(self.header):
            raise ValueError(f"cannot resume {path}: it is not this run's metrics file")
        rows = lines[1:]
        if rows:
            try:
                self._final_from(rows[-1].split(","))
            except (ValueError, IndexError) as exc:
                raise ValueError(f"cannot resume {path}: its last row is not whole "
                                 f"({exc})") from None
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        if len(whole) < len(data):
            os.ftruncate(self._fd, len(whole))
        self.rows_written = len(rows)

    def _final_from(self, cells: list[str]) -> None:
        lam = cells[2:2 + self.max_agents * self.K]
        ids = [n for n in range(self.max_agents) if lam[n * self.K] != ""]
        multipliers = np.array([[float(lam[n * self.K + k]) for k in range(self.K)]
                                for n in ids])
        tail = cells[2 + self.max_agents * self.K + 3:]  # past mean, spread, disagreement
        J = float(tail[0]) if tail[0] else None
        G = np.array([float(x) for x in tail[1:]]) if J is not None else None
        self.last_row = int(cells[0])
        self.final = {"round": self.last_row, "live": len(ids), "ids": ids,
                      "multipliers": multipliers, "J": J, "G": G, "policy": None}

    def _cells(self, ids, multipliers: np.ndarray) -> list[str]:
        cells = [""] * (self.max_agents * self.K)
        values = multipliers.tolist()
        for i, n in enumerate(ids):
            for k in range(self.K):
                cells[n * self.K + k] = repr(values[i][k])
        return cells

    def write(self, r: int, ids, multipliers: np.ndarray, critics: np.ndarray | None,
              tables: np.ndarray | None, evaluate, effective: np.ndarray | None = None):
        """The row of round ``r`` for agents ``ids`` (ascending), with their multipliers (N, K),
        critics (N, d; None when their sizes differ) and, at an evaluation round, their policy
        tables (N, S, A), judged by ``evaluate(tables, ids) -> (J, G)``; in a file with the
        effective multipliers' columns, theirs (N, K; None: empty cells). Returns (J, G)."""
        ids = list(ids)
        J = G = None
        if tables is not None:
            J, G = evaluate(tables, tuple(ids))
        row = [str(r), str(len(ids)), *self._cells(ids, multipliers), fmt(multipliers.mean()),
               fmt(multiplier_spread(multipliers)),
               fmt(None if critics is None else critic_disagreement(critics)), fmt(J)]
        row += [fmt(None if G is None else G[k]) for k in range(self.K)]
        if self.effective:
            if effective is None:
                row += [""] * (self.max_agents * self.K + 1)
            else:
                row += [*self._cells(ids, effective), fmt(multiplier_spread(effective))]
        os.write(self._fd, (",".join(row) + "\n").encode())
        self.last_row = r
        self.rows_written += 1
        self.final = {"round": r, "live": len(ids), "ids": ids, "multipliers": multipliers,
                      "J": J, "G": None if G is None else np.asarray(G, dtype=float),
                      "policy": tables if J is not None else None,
                      "effective": effective if self.effective else None}
        return J, G

    def close(self) -> None:
        if self._fd is not None:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None
