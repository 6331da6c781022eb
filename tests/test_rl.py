"""scripts/train_rl.py: a Stable-Baselines3 agent trained for a few thousand control steps
on ScanEnv's delta-action mode (russ_sim.rl.SteerScanTask) beats a random policy, and the
zero-action policy, on its own reward over the same evaluation seeds."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

# 500 decisions = 5000 env control steps (50 s simulated): 57-75 s measured on 2 loaded cores.
TIMESTEPS = 500
EVAL_EPISODES = 5
# Return of a 30-decision episode is in [−30, 60]. Measured on seeds 10000..10004: this
# test's agent 45.7, random 31.2, zero 29.8; an untrained SAC (1 decision, no update)
# 35.9 — better than random by 4.8 on 3/5 seeds and than zero by 6.2 — so it fails the
# margins below, which the trained agent clears by ~5-8 points.
MARGIN_OVER_RANDOM = 10.0
MARGIN_OVER_ZERO = 8.0


def test_sb3_agent_beats_random_and_zero(tmp_path):
    import train_rl  # scripts/ is on sys.path (tests/conftest.py)

    r = train_rl.train_and_evaluate(TIMESTEPS, seed=0, eval_episodes=EVAL_EPISODES, algo="sac",
                                    out=tmp_path / "agent.zip", verbose=True)
    assert r["model"].is_file() and not list(tmp_path.glob("*.tmp"))
    d_random = r["trained"] - r["random"]
    d_zero = r["trained"] - r["zero"]
    msg = (f"trained {np.round(r['trained'], 1)}, random {np.round(r['random'], 1)}, "
           f"zero {np.round(r['zero'], 1)} on seeds {r['eval_seeds']}")
    assert d_random.mean() > MARGIN_OVER_RANDOM, msg
    assert (d_random > 0).sum() >= EVAL_EPISODES - 1, msg
    assert d_zero.mean() > MARGIN_OVER_ZERO, msg


def test_saved_agent_reloads_and_acts(tmp_path):
    """The --out file is a loadable SB3 model whose actions fit the task's action space."""
    from stable_baselines3 import SAC

    import train_rl
    from russ_sim.rl import make_steer_env

    env = make_steer_env(horizon=3)
    model = train_rl.build_model("sac", env, seed=1, learning_starts=5)
    model.learn(total_timesteps=10)
    path = train_rl.atomic_save(model, tmp_path / "tiny")
    assert path.name == "tiny.zip" and path.is_file()
    again = SAC.load(path, device="cpu")
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    a = again.predict(obs, deterministic=True)[0]
    assert env.action_space.contains(a)
    np.testing.assert_allclose(a, model.predict(obs, deterministic=True)[0], atol=1e-6)
    env.close()
