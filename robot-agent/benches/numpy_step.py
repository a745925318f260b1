#!/usr/bin/env python3
"""NumPy/SciPy peer of one receding-horizon LC-NS-KMP control step (method.md §8, §10).

A straightforward implementation, as a Python user would write it: per step build the window
kernel matrix K, factor K + λΣ', form P and q(ζ), solve the non-negative QP with SciPy
(L-BFGS-B with bounds α ≥ 0 and the analytic gradient) and return the output at the current
point. No precomputation across steps.

Usage: numpy_step.py CASE.json  — CASE.json is written by
`cargo run --release -p kgrl-robot-agent --example bench_primitives`; prints one JSON line
{"median_us", "p99_us", "steps", "max_abs_diff"} (diff against the Rust outputs in the case).
"""
import json
import sys
import time

import numpy as np
import scipy.linalg
import scipy.optimize


def step(case, n, zeta):
    s = np.asarray(case["s"])
    mu = np.asarray(case["mu"])
    sig = np.asarray(case["sigma_lc"])
    N, O = mu.shape
    lam, beta, h = case["lambda"], case["beta"], case["h"]
    ell, amp = case["length_scale"], case["amplitude"]
    gamma = lam + beta
    r = min(n, N) - 1
    e = min(r + h, N - 1)
    idx = np.arange(r, e + 1)
    W = len(idx)
    sw = s[idx]
    k = amp**2 * np.exp(-((sw[:, None] - sw[None, :]) ** 2) / (2 * ell**2))
    K = np.kron(k, np.eye(O))
    S = scipy.linalg.block_diag(*sig[idx])
    c_fac = scipy.linalg.cho_factor(K + lam * S)
    mu_w = mu[idx].reshape(-1)
    KAmu = K @ scipy.linalg.cho_solve(c_fac, mu_w)
    Khat = K[:, :O]
    k0 = amp**2
    T = (beta / gamma) * (Khat - K @ scipy.linalg.cho_solve(c_fac, Khat)) / k0
    # Constraints of the window: G_bar (WO × m), c (m).
    cols, cs = [], []
    for j, i in enumerate(idx):
        for g, c in case["constraints"][i]:
            col = np.zeros(W * O)
            col[j * O:(j + 1) * O] = g
            cols.append(col)
            cs.append(c)
    eta0 = KAmu + T @ zeta
    if cols:
        G = np.array(cols).T
        c = np.array(cs)
        M = K @ scipy.linalg.cho_solve(c_fac, S @ G)
        P = G.T @ M
        P = 0.5 * (P + P.T)
        q = G.T @ eta0 - c
        res = scipy.optimize.minimize(
            lambda a: 0.5 * a @ P @ a + q @ a,
            np.zeros(len(q)),
            jac=lambda a: P @ a + q,
            method="L-BFGS-B",
            bounds=[(0, None)] * len(q),
            options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000},
        )
        alpha = res.x
        eta = eta0 + M @ alpha
    else:
        eta = eta0
    return eta[:O]


def main():
    case = json.load(open(sys.argv[1]))
    zetas = np.asarray(case["zeta"])
    ns = case["n"]
    rust = np.asarray(case["rust_out"])
    times = []
    diff = 0.0
    for k, (n, z) in enumerate(zip(ns, zetas)):
        t0 = time.perf_counter()
        out = step(case, n, z)
        times.append(time.perf_counter() - t0)
        diff = max(diff, float(np.max(np.abs(out - rust[k]))))
    t = np.asarray(times) * 1e6
    print(json.dumps({"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)), "steps": len(t), "max_abs_diff": diff}))


if __name__ == "__main__":
    main()
