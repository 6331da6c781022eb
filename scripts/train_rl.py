"""Train a Stable-Baselines3 agent on ScanEnv's delta-action mode and compare it with a
random and a zero-action policy on the same evaluation seeds.

The task (russ_sim.rl.SteerScanTask): the probe starts on the skin over the artery at a
random station, lateral offset (±12 mm) and desired force (1–9 N); the wrapper scans along
the arm at 12 mm/s while the agent steers across the arm and sets the force, from a 7-number
observation (vessel position found in the B-mode image, estimated force, its own commanded
force, its lateral displacement, time). Reward per decision (ground truth, as RL rewards
are): vessel centring in the image + the env's force term + the env's safety term.

    python scripts/train_rl.py [--timesteps 2000] [--seed 0] [--eval-episodes 10]
                               [--algo sac|ppo] [--out runs/rl/steer_sac.zip]

Prints the mean episode return (± standard error) of the trained agent, the random and the
zero-action policies, and exits 1 if the agent does not beat the random policy.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import russ_sim  # noqa: F401  (first: the headless GL backend before MuJoCo loads)

import numpy as np

from russ_sim.atomic import atomic_path

EVAL_SEED0 = 10_000  # evaluation seeds EVAL_SEED0 + i: never the training episodes' draws


def build_model(algo: str, env, seed: int, **overrides):
    import torch

    from stable_baselines3 import PPO, SAC

    net = dict(net_arch=[64, 64])
    if algo == "sac":
        # Small nets, several gradient steps per decision: a decision costs ~20-40 ms of
        # simulation (one B-mode frame), an update ~2-3 ms, so updates are the cheap part.
        kw = dict(policy_kwargs=net, learning_starts=150, batch_size=128, buffer_size=50_000, gamma=0.7,
                  learning_rate=1e-3, train_freq=1, gradient_steps=8, ent_coef="auto_0.1")
        kw.update(overrides)
        return SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **kw)
    if algo == "ppo":
        kw = dict(policy_kwargs=dict(net_arch=[64, 64], activation_fn=torch.nn.Tanh), n_steps=300, batch_size=100,
                  n_epochs=10, gamma=0.7, learning_rate=1e-3)
        kw.update(overrides)
        return PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **kw)
    raise ValueError(f"algo must be 'sac' or 'ppo', got {algo!r}")


def atomic_save(model, out: Path) -> Path:
    """model.save to a temporary file next to `out`, then os.replace (no half-written zip)."""
    out = Path(out)
    if out.suffix != ".zip":
        out = out.with_suffix(".zip")  # SB3 appends .zip otherwise
    with atomic_path(out, ".zip.tmp") as tmp, open(tmp, "wb") as f:  # a file object: SB3 writes it as given
        model.save(f)
    return out


def train_and_evaluate(timesteps: int = 2000, seed: int = 0, eval_episodes: int = 10, algo: str = "sac",
                       out: Path | None = None, horizon: int = 30, verbose: bool = True,
                       policies: tuple[str, ...] = ("trained", "random", "zero"), **algo_kwargs) -> dict:
    """Train, evaluate trained / random / zero on seeds EVAL_SEED0 + 0..eval_episodes-1.
    Returns the per-episode returns and timings."""
    import torch

    from russ_sim.rl import evaluate, make_steer_env, random_policy, zero_policy

    torch.set_num_threads(1)  # multi-threaded torch on shared cores is catastrophically slow
    env = make_steer_env(horizon=horizon)
    model = build_model(algo, env, seed, **algo_kwargs)
    t0 = time.perf_counter()
    model.learn(total_timesteps=int(timesteps))  # SB3 seeds the first reset with `seed`
    train_s = time.perf_counter() - t0
    saved = atomic_save(model, out) if out is not None else None

    seeds = [EVAL_SEED0 + i for i in range(eval_episodes)]
    t1 = time.perf_counter()

    def agent(obs, rng):
        return model.predict(obs, deterministic=True)[0]

    candidates = {"trained": (agent, 0), "random": (random_policy, seed), "zero": (zero_policy, 0)}
    result = {"algo": algo, "timesteps": int(timesteps), "seed": int(seed), "eval_seeds": seeds, "horizon": horizon,
              "train_s": train_s, "model": saved}
    for name in policies:  # the same env, reset with the same seeds: the same start states
        policy, rng_seed = candidates[name]
        result[name] = evaluate(env, policy, seeds, rng_seed=rng_seed)
    result["eval_s"] = time.perf_counter() - t1
    env.close()
    if verbose:
        print_result(result)
    return result


def _ms(x: np.ndarray) -> str:
    se = x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return f"{x.mean():7.2f} ± {se:5.2f}"


def print_result(r: dict) -> None:
    n = len(r["eval_seeds"])
    best = 2.0 * r["horizon"]
    print(f"train_rl: {r['algo'].upper()} for {r['timesteps']} decisions (seed {r['seed']}) in {r['train_s']:.1f} s; "
          f"evaluation on seeds {r['eval_seeds'][0]}..{r['eval_seeds'][-1]} ({n} episodes, {r['eval_s']:.1f} s)")
    print(f"  mean episode return ± s.e. (max {best:.0f}: vessel centred and force on target every decision)")
    for k in ("trained", "random", "zero"):
        if k in r:
            print(f"  {k:<8} {_ms(r[k])}")
    for k in ("random", "zero"):
        if k in r and "trained" in r:
            d = r["trained"] - r[k]
            wins = int((d > 0).sum())
            print(f"  trained − {k + ',':<7} paired over the seeds: {_ms(d)} (better on {wins}/{n} seeds)")
    if r["model"] is not None:
        print(f"  model written to {r['model']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--timesteps", type=int, default=2000,
                    help="agent decisions to train for (each 10 control steps = 0.1 s simulated)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--algo", choices=("sac", "ppo"), default="sac")
    ap.add_argument("--horizon", type=int, default=30, help="decisions per episode (30 = 3 s of scanning)")
    ap.add_argument("--out", type=Path, default=Path("runs/rl/steer_sac.zip"), help="where to save the model (.zip)")
    args = ap.parse_args(argv)
    r = train_and_evaluate(args.timesteps, args.seed, args.eval_episodes, args.algo, args.out, args.horizon)
    if not r["trained"].mean() > r["random"].mean():
        print("train_rl: FAILED — the trained agent does not beat the random policy", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
