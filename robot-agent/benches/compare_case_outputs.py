#!/usr/bin/env python3
"""Compare two builds of `robot-agent-tools primitive eval` on generated rollout case files.

    python3 robot-agent/benches/compare_case_outputs.py OLD_BIN NEW_BIN [--dir DIR]

Writes 48 case files (O = 2, 3, 6; h = 0, 5, 30 and the whole reference; KGRL, EU-KGRL, the
corrected EU-KGRL and the constrained residual baseline; a ±0.25 box on the first two outputs and,
for O ≥ 3, a slab of two parallel half-planes) into DIR (default: a temporary folder), evaluates
each with both binaries and prints, per case, the largest difference of the trajectory and the null
trajectory relative to the trajectory's largest absolute value, and both `max_violation`s. Exits 1
when an output's keys, method or window differ or a binary fails. Used for issue 32 item 7 (the
faer precompute against the build before it); see BENCHMARKS.md "Primitives".
"""
import json
import math
import random
import subprocess
import sys
import tempfile
from pathlib import Path


def reference(n, o, rng):
    mu = [[0.3 * math.sin(3 * i / (n - 1) + d) + 0.05 * d * i / n for d in range(o)] for i in range(n)]
    sigma = []
    for i in range(n):
        a = [[rng.uniform(-1, 1) for _ in range(o)] for _ in range(o)]
        sc = 1e-4 + 2e-2 * i / n
        sigma.append([[0.2 * sc * sum(a[r][k] * a[c][k] for k in range(o)) + (sc if r == c else 0.0)
                       for c in range(o)] for r in range(o)])
    return mu, sigma


def write_cases(folder):
    rng = random.Random(7)
    paths = []
    for o in (2, 3, 6):
        n = 120
        mu, sigma = reference(n, o, rng)
        for h in (0, 5, 30, None):
            for method in ("kgrl", "eu", "eu_corrected", "residual_constrained"):
                g = [[0.0] * o for _ in range(4)]
                g[0][0], g[1][0], g[2][1], g[3][1] = 1.0, -1.0, 1.0, -1.0
                c = [-0.25] * 4
                if o >= 3:
                    g.append([1.0, 1.0] + [0.5] * (o - 2))
                    c.append(-0.3)
                    g.append([-2.0, -2.0] + [-1.0] * (o - 2))
                    c.append(-0.7)
                case = {"mode": "rollout", "reference": {"mu": mu, "sigma": sigma},
                        "kernel": {"type": "rbf", "length_scale": 0.1, "amplitude": 1.0},
                        "lambda": 20.0, "beta": 20.0, "constraints": {"G": g, "c": c},
                        "zeta": [[rng.uniform(-1, 1) for _ in range(o)] for _ in range(n + 3)]}
                if h is not None:
                    case["window"] = {"start": 1, "length": h}
                if method.startswith("eu"):
                    se = [[1e-3 if r == cc else 2e-4 for cc in range(o)] for r in range(o)]
                    case["eu"] = {"t_s": 60, "C_mod": 20.0, "Sigma_E": se,
                                  "null_trajectory_correction": method == "eu_corrected"}
                if method == "residual_constrained":
                    case["residual"] = True
                path = folder / f"case{len(paths):02d}_o{o}_h{'all' if h is None else h}_{method}.json"
                path.write_text(json.dumps(case))
                paths.append(path)
    return paths


def main():
    args = sys.argv[1:]
    folder = None
    if "--dir" in args:
        i = args.index("--dir")
        folder = Path(args[i + 1])
        del args[i:i + 2]
    if len(args) != 2:
        sys.exit(__doc__)
    old, new = args
    folder = folder or Path(tempfile.mkdtemp(prefix="kgrl-cases-"))
    folder.mkdir(parents=True, exist_ok=True)
    worst, bad = 0.0, False
    for path in write_cases(folder):
        outs = []
        for binary in (old, new):
            run = subprocess.run([binary, "primitive", "eval", str(path)], capture_output=True, text=True)
            if run.returncode != 0:
                print(f"{path.name}: {binary} failed: {run.stderr.strip()[-300:]}")
                bad = True
                break
            outs.append(json.loads(run.stdout))
        if len(outs) != 2:
            continue
        a, b = outs
        scale = max(abs(v) for row in a["trajectory"] for v in row)
        rel = max(abs(x - y) / scale
                  for key in ("trajectory", "null_trajectory")
                  for ra, rb in zip(a[key], b[key]) for x, y in zip(ra, rb))
        same = sorted(a) == sorted(b) and a["method"] == b["method"] and a.get("window") == b.get("window")
        bad |= not same
        worst = max(worst, rel)
        print(f"{path.name}: relative difference {rel:.2e}; max_violation {a['max_violation']:.1e} / "
              f"{b['max_violation']:.1e}{'' if same else '; KEYS, METHOD OR WINDOW DIFFER'}")
    print(f"largest relative difference: {worst:.2e} ({folder})")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
