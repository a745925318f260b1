#!/usr/bin/env bash
# The main job: simulated EU-KGRL training across the real processes, on this machine.
# `kgrl run` starts a learner (TQC, tch on CPU, or CUDA when present) and a robot agent (the
# thesis's 2-D simulation, LC-NS-KMP + the policy) as separate processes talking Zenoh
# peer-to-peer on loopback, records every episode, and writes the run's CSV, summary.json and
# figures. Ctrl-C stops it cleanly (agents first, then the learner, which checkpoints).
#
#   make demo                                # EU-KGRL, seed 0, 250 episodes → runs/main
#   make demo ARGS="--episodes 20"           # a quick look
#   make demo ARGS="--method kgrl --seed 3"  # any `kgrl run` flag (kgrl run --help)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# One `--workspace` invocation: the same feature unification as `make test`, so nothing rebuilds.
cargo build --release --workspace --bins
# shellcheck disable=SC2086  # ARGS is a list of flags
exec "$CARGO_TARGET_DIR/release/kgrl" run ${ARGS:-}   # default --out runs/main
