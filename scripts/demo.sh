#!/usr/bin/env bash
# The main job. Until the simulated EU-KGRL training across the real processes exists (see
# README "Status"), this runs the smoke checks of every heavy dependency through the real stacks:
# zenoh (two peers on loopback), tch (an MLP trained on CPU), OpenCV (undistort + solvePnP),
# ONNX Runtime (a tiny model) and Rerun (an .rrd file read back by the viewer's CLI).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
echo "demo: the simulated training is not built yet; running the dependency smoke checks instead"
# One `--workspace` invocation: the same feature unification as `make test`, so nothing rebuilds.
cargo test --release --workspace \
  --test zenoh_smoke --test tch_smoke --test opencv_smoke --test onnx_smoke --test rerun_smoke
echo "demo: all smoke checks passed"
