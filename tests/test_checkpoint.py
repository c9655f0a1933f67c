"""agent/checkpoint.py: a checkpoint says whose it is. An agent pointed at another run's, or at
one written under another learner config, refuses it with one line naming why, unless it is
told to warm-start; a damaged one is an error that says so."""

from __future__ import annotations

import numpy as np
import pytest

from agent import checkpoint as ckpt
from agent.learner import Learner
from environment import game_from_config
from runtime.config import load_config
from runtime.seeds import ROLE_AGENT, role_rng


def saved(tmp_path, cfg, run_id="run-a"):
    learner = Learner(2, cfg, game_from_config(cfg))
    ckpt.save(str(tmp_path), 2, learner.state_arrays(), role_rng(0, ROLE_AGENT, 2), 300,
              run_id, cfg)
    return learner


def test_a_checkpoint_resumes_in_its_own_run(tmp_path):
    cfg = load_config("tuned", None, {"policy": "mlp_softmax", "mlp_hidden": 4})
    learner = saved(tmp_path, cfg)
    state, rng, done = ckpt.load(str(tmp_path), 2, learner, "run-a", cfg)
    assert done == 300 and np.array_equal(state.theta, learner.state.theta)
    assert rng.random() == role_rng(0, ROLE_AGENT, 2).random()


def test_another_runs_checkpoint_is_refused_unless_warm_started(tmp_path):
    cfg = load_config("tuned")
    learner = saved(tmp_path, cfg)
    with pytest.raises(ckpt.CheckpointMismatch, match="is of run 'run-a', not of this run "
                       "'run-b'; pass --warm-start"):
        ckpt.load(str(tmp_path), 2, learner, "run-b", cfg)
    assert ckpt.load(str(tmp_path), 2, learner, "run-b", cfg, warm_start=True)[2] == 300


def test_another_learner_configs_checkpoint_is_refused_naming_the_keys(tmp_path):
    cfg = load_config("tuned")
    learner = saved(tmp_path, cfg)
    other = load_config("tuned", None, {"beta0": 3.0, "game.h": 0.5})
    with pytest.raises(ckpt.CheckpointMismatch,
                       match=r"another learner config \(beta0, game.cournot.h differ\)"):
        ckpt.load(str(tmp_path), 2, learner, "run-a", other)
    assert ckpt.load(str(tmp_path), 2, learner, "run-a", other, warm_start=True) is not None
    # what does not shape the learner may change: the seed, the rounds, the deadlines
    same = load_config("tuned", None, {"seed": 9, "steps": 5, "round_deadline": 3.0})
    assert ckpt.fingerprint(same) == ckpt.fingerprint(cfg)
    assert ckpt.load(str(tmp_path), 2, learner, "run-a", same) is not None


def test_a_checkpoint_that_records_no_run_is_refused(tmp_path):
    cfg = load_config("tuned")
    learner = Learner(2, cfg, game_from_config(cfg))
    ckpt.save(str(tmp_path), 2, learner.state_arrays(), role_rng(0, ROLE_AGENT, 2), 10)
    with pytest.raises(ckpt.CheckpointMismatch, match="records no run id"):
        ckpt.load(str(tmp_path), 2, learner, "run-a", cfg)


def test_a_checkpoint_of_another_policy_or_size_or_a_damaged_one_says_so(tmp_path):
    mlp = load_config("tuned", None, {"policy": "mlp_softmax", "mlp_hidden": 4})
    saved(tmp_path, mlp)
    linear = load_config("tuned")
    with pytest.raises(ckpt.CheckpointError, match="its policy is mlp_softmax, this run's is "
                       "linear_softmax"):
        ckpt.load(str(tmp_path), 2, Learner(2, linear, game_from_config(linear)))
    bigger = load_config("tuned", None, {"policy": "mlp_softmax", "mlp_hidden": 5})
    with pytest.raises(ckpt.CheckpointError, match="dimensions"):
        ckpt.load(str(tmp_path), 2, Learner(2, bigger, game_from_config(bigger)))
    with open(ckpt.checkpoint_path(str(tmp_path), 2), "r+b") as fh:
        fh.truncate(100)
    with pytest.raises(ckpt.CheckpointError, match="not a readable checkpoint"):
        ckpt.load(str(tmp_path), 2, Learner(2, mlp, game_from_config(mlp)))
    assert ckpt.load(str(tmp_path), 3, Learner(3, mlp, game_from_config(mlp))) is None


def test_a_key_added_later_leaves_the_fingerprint_of_the_rule_it_keeps():
    """pid_smooth = 0 is the rule as it was before the key existed: left out of the learner
    keys there, so that checkpoints saved before it still match; any other value counts."""
    import hashlib
    import json

    old = load_config("pid")
    before = {k: v for k, v in ckpt.learner_config(old).items()}
    assert "pid_smooth" not in before and "pid_kp" in before
    assert ckpt.fingerprint(old) == hashlib.sha256(
        json.dumps(before, sort_keys=True).encode()).hexdigest()[:16]
    assert ckpt.learner_config(load_config("tuned"))["pid_smooth"] == 0.99
    assert ckpt.fingerprint(load_config("pid", None, {"pid_smooth": 0.5})) != \
        ckpt.fingerprint(old)
