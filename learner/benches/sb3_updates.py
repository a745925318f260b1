"""sb3-contrib TQC gradient steps per second, for learner/examples/bench_updates.rs.

Installs sb3-contrib and gymnasium into the running interpreter's environment if missing, builds
TQC on a dummy Box env of the given dims with the same settings as the Rust benchmark, fills the
replay buffer with random transitions and times `model.train(gradient_steps=N, batch_size=256)`.
Prints one JSON object.

Usage: python learner/benches/sb3_updates.py --obs 2 --act 2 --updates 300 --reps 3 --threads 2
"""

import argparse
import importlib.util
import json
import subprocess
import sys
import time


def ensure_installed():
    missing = [m for m in ("sb3_contrib", "gymnasium") if importlib.util.find_spec(m) is None]
    if missing:
        print(f"installing sb3-contrib gymnasium (missing: {missing})", file=sys.stderr)
        subprocess.check_call([sys.executable, "-m", "pip", "install", "-q", "sb3-contrib", "gymnasium"])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs", type=int, required=True)
    p.add_argument("--act", type=int, required=True)
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--fill", type=int, default=10000)
    a = p.parse_args()
    ensure_installed()

    import gymnasium as gym
    import numpy as np
    import sb3_contrib
    import torch as th
    from sb3_contrib import TQC
    from stable_baselines3.common.logger import configure

    th.set_num_threads(a.threads)

    class Dummy(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (a.obs,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (a.act,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(a.obs, np.float32), {}

        def step(self, action):
            return np.zeros(a.obs, np.float32), 0.0, False, False, {}

    # Same settings as the Rust side (thesis simulation preset, 2x256, 2 critics x 25 quantiles).
    model = TQC(
        "MlpPolicy",
        Dummy(),
        learning_rate=1e-3,
        buffer_size=a.fill,
        learning_starts=0,
        batch_size=256,
        tau=0.02,
        gamma=0.99,
        train_freq=8,
        gradient_steps=8,
        ent_coef="auto",
        target_entropy=-float(a.act),
        top_quantiles_to_drop_per_net=2,
        policy_kwargs=dict(net_arch=[256, 256], n_critics=2, n_quantiles=25),
        device="cpu",
        seed=0,
    )
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(0)
    rb = model.replay_buffer
    n = a.fill
    rb.observations[:n, 0] = rng.uniform(-1, 1, (n, a.obs))
    rb.next_observations[:n, 0] = rng.uniform(-1, 1, (n, a.obs))
    rb.actions[:n, 0] = rng.uniform(-1, 1, (n, a.act))
    rb.rewards[:n, 0] = rng.uniform(-1, 1, n)
    rb.dones[:n, 0] = (rng.uniform(0, 1, n) < 0.05).astype(np.float32)
    rb.pos, rb.full = 0, True

    model.train(gradient_steps=20, batch_size=256)  # warm-up
    rates = []
    for _ in range(a.reps):
        t0 = time.perf_counter()
        model.train(gradient_steps=a.updates, batch_size=256)
        rates.append(a.updates / (time.perf_counter() - t0))
    rates.sort()
    print(
        json.dumps(
            {
                "obs": a.obs,
                "act": a.act,
                "updates_per_s": rates[len(rates) // 2],
                "all_updates_per_s": rates,
                "threads": th.get_num_threads(),
                "torch": th.__version__,
                "sb3_contrib": sb3_contrib.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
