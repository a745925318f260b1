#!/usr/bin/env python3
"""The Python peer of one 2-D training run: the thesis's kind of stack, end to end.

sb3-contrib TQC (the thesis's learner) trains on a gymnasium environment whose step is the NumPy
LC-NS-KMP step of `robot-agent/benches/numpy_step.py` followed by the 2-D simulation's rules
(method.md §14.1), all in one Python process, as the thesis ran it. It does the same run as
`kgrl run --method M --seed S --episodes E`:

* the primitive, the start, the seeded goals, the scene and the rules come from the case file
  `robot-agent-tools sim2d case` writes (the Rust fit of demonstrations -> GMM -> GMR is not redone:
  that is a one-off of well under a second on either side);
* the TQC settings are the thesis's simulation settings (method.md §12) with sb3-contrib's
  defaults elsewhere (learning_starts 100, buffer 10^6, batch 256, 2 x 256 networks,
  2 critics x 25 quantiles), as `learner --settings` uses them;
* training stops after E episodes (`StopTrainingOnMaxEpisodes`).

Before training it checks the primitive against the Rust outputs in the case (`rust_out`) and
refuses to time a different computation.

Usage: sb3_sim2d.py --case CASE.json --out DIR [--threads 2]
Prints one JSON object (wall clock, episodes, transitions, gradient steps, success) and writes
DIR/episodes.csv (episode, return, success, action cost, obstacle cost, terminal reward, length,
goal x, goal y, zone entries).
"""

import argparse
import csv
import importlib.util
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "robot-agent", "benches"))


def ensure_installed():
    missing = [m for m in ("sb3_contrib", "gymnasium") if importlib.util.find_spec(m) is None]
    if missing:
        print(f"installing sb3-contrib gymnasium (missing: {missing})", file=sys.stderr)
        subprocess.check_call([sys.executable, "-m", "pip", "install", "-q", "sb3-contrib", "gymnasium"])


def orient(a, b, c):
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def on_segment(a, b, p):
    return min(a[0], b[0]) <= p[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= p[1] <= max(a[1], b[1])


def segments_intersect(p1, p2, q1, q2):
    """Closed segments [p1, p2] and [q1, q2] intersect (touching counts)."""
    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0 > d2) or (d1 < 0 < d2)) and ((d3 > 0 > d4) or (d3 < 0 < d4)):
        return True
    return (
        (d1 == 0 and on_segment(q1, q2, p1))
        or (d2 == 0 and on_segment(q1, q2, p2))
        or (d3 == 0 and on_segment(p1, p2, q1))
        or (d4 == 0 and on_segment(p1, p2, q2))
    )


def segment_distance(g, a, b):
    dx, dy = b[0] - a[0], b[1] - a[1]
    len2 = dx * dx + dy * dy
    if len2 == 0.0:
        return ((g[0] - a[0]) ** 2 + (g[1] - a[1]) ** 2) ** 0.5
    t = min(max(((g[0] - a[0]) * dx + (g[1] - a[1]) * dy) / len2, 0.0), 1.0)
    return ((a[0] + t * dx - g[0]) ** 2 + (a[1] + t * dy - g[1]) ** 2) ** 0.5


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--case", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--threads", type=int, default=2)
    # Off by default, as sb3 users run it; on, PyTorch flushes denormal floats to zero like the
    # Rust learner does (learner/src/float_env.rs), to see what that setting alone is worth.
    p.add_argument("--flush-denormal", action="store_true")
    a = p.parse_args()
    t_start = time.perf_counter()
    ensure_installed()

    import gymnasium as gym
    import numpy as np
    import sb3_contrib
    import torch as th
    from sb3_contrib import TQC
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

    import numpy_step

    th.set_num_threads(a.threads)
    if a.flush_denormal and not th.set_flush_denormal(True):
        sys.exit("torch.set_flush_denormal is not supported on this CPU")
    case = json.load(open(a.case))
    geo, rules = case["geometry"], case["rules"]
    walls = [(w["a"], w["b"]) for w in geo["walls"]]
    zone = geo["zone"]
    mu_g = np.asarray(geo["mu_g"])

    # Fidelity: the NumPy step must give the Rust primitive's outputs.
    diff = 0.0
    for n, z, r in zip(case["n"], case["zeta"], case["rust_out"]):
        diff = max(diff, float(np.max(np.abs(numpy_step.step(case, n, np.asarray(z)) - np.asarray(r)))))
    if not diff < 1e-6:
        sys.exit(f"sb3_sim2d: the NumPy primitive differs from the Rust one by {diff:.3e} m (limit 1e-6)")

    class Sim2dEnv(gym.Env):
        """The 2-D simulation (method.md §14.1) driven through the NumPy LC-NS-KMP step."""

        observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

        def __init__(self):
            self.episode = -1
            self.rows = []

        def obs(self):
            return (self.p - mu_g).astype(np.float32)

        def reset(self, seed=None, options=None):
            self.episode += 1
            # SB3's vector env resets once more after the last episode, before the callback
            # stops training; that episode never runs, so it takes μ_g as its goal.
            goals = case["goals"]
            self.goal = goals[self.episode] if self.episode < len(goals) else list(mu_g)
            self.p = np.asarray(case["start"], float)
            self.n, self.blocked = 0, 0
            self.ret = self.act_cost = self.obs_cost = self.term = 0.0
            self.zone_entries = 0
            return self.obs(), {}

        def step(self, action):
            self.n += 1
            prev = self.p
            p_cmd = numpy_step.step(case, self.n, np.asarray(action, float))
            blocked = not np.all(np.isfinite(p_cmd)) or any(
                segments_intersect(prev, p_cmd, wa, wb) for wa, wb in walls
            )
            if blocked:
                self.blocked += 1
            else:
                self.p, self.blocked = p_cmd, 0
            dp = self.p - prev
            r_a = -rules["action_weight"] * float(dp @ dp)
            d = float(np.hypot(*(self.p - np.asarray(geo["obstacle"]))))
            r0 = geo["obstacle_cost_radius"]
            r_o = -rules["obstacle_weight"] * (r0 - d) if d <= r0 else 0.0
            success = segment_distance(self.goal, prev, self.p) < geo["success_radius"]
            r_t = rules["success_reward"] if success else 0.0
            terminated = success or self.blocked >= rules["block_limit"]
            truncated = not terminated and self.n >= rules["horizon"]
            in_zone = (
                not blocked
                and zone["first"] <= self.n <= zone["last"]
                and zone["g"][0] * self.p[0] + zone["g"][1] * self.p[1] < zone["c"] - 1e-6
            )
            reward = r_a + r_o + r_t
            self.ret += reward
            self.act_cost += r_a
            self.obs_cost += r_o
            self.term += r_t
            self.zone_entries += int(in_zone)
            if terminated or truncated:
                self.rows.append(
                    [self.episode, self.ret, int(success), self.act_cost, self.obs_cost, self.term, self.n,
                     self.goal[0], self.goal[1], self.zone_entries]
                )
            return self.obs(), reward, terminated, truncated, {}

    env = Sim2dEnv()
    episodes = case["episodes"]
    model = TQC(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        tau=0.02,
        gamma=0.99,
        train_freq=8,
        gradient_steps=8,
        ent_coef="auto",
        target_entropy=-2.0,
        policy_kwargs=dict(net_arch=[256, 256], n_critics=2, n_quantiles=25),
        device="cpu",
        seed=case["seed"],
    )
    t_learn = time.perf_counter()
    model.learn(
        total_timesteps=episodes * rules["horizon"] + 1,
        callback=StopTrainingOnMaxEpisodes(max_episodes=episodes),
    )
    t_end = time.perf_counter()

    # Adam's first moments at the end: how many are denormal (nonzero, below the smallest normal
    # float) or exactly zero, per optimiser (compare the Rust learner's checkpoint).
    tiny = th.finfo(th.float32).tiny
    moments = {}
    for name, opt in (("actor", model.actor.optimizer), ("critic", model.critic.optimizer)):
        n = denormal = zero = 0
        for state in opt.state.values():
            m = state["exp_avg"]
            n += m.numel()
            denormal += int(((m != 0) & (m.abs() < tiny)).sum())
            zero += int((m == 0).sum())
        moments[name] = {"n": n, "denormal": denormal, "zero": zero}

    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "episodes.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "return", "success", "action_cost", "obstacle_cost", "terminal_reward",
                    "length", "goal_x", "goal_y", "zone_entries"])
        w.writerows(env.rows)
    succ = [r[2] for r in env.rows]
    print(
        json.dumps(
            {
                "wall_clock_s": t_end - t_start,
                "learn_s": t_end - t_learn,
                "episodes": len(env.rows),
                "transitions": int(model.num_timesteps),
                "gradient_steps": int(model._n_updates),
                "success_mean": float(np.mean(succ)) if succ else None,
                "final50_success": float(np.mean(succ[-50:])) if succ else None,
                "restricted_zone_entries": int(sum(r[9] for r in env.rows)),
                "primitive_max_abs_diff": diff,
                "adam_first_moments": moments,
                "threads": th.get_num_threads(),
                "torch": th.__version__,
                "sb3_contrib": sb3_contrib.__version__,
                "numpy": np.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
