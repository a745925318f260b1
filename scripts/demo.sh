#!/usr/bin/env bash
# The main job. Until the simulated EU-KGRL training across the real processes exists (see
# README "Status"), this runs the smoke checks of every heavy dependency through the real stacks:
# zenoh (two peers on loopback), tch (an MLP trained on CPU), OpenCV (undistort + solvePnP),
# ONNX Runtime (a tiny model) and Rerun (an .rrd file read back by the viewer's CLI).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
echo "demo: the simulated training is not built yet; running the dependency smoke checks instead"
cargo test --release -p kgrl-tests --test zenoh_smoke
cargo test --release -p kgrl-learner --test tch_smoke
cargo test --release -p kgrl-vision --test opencv_smoke --test onnx_smoke
cargo test --release -p kgrl-viz --test rerun_smoke
echo "demo: all smoke checks passed"
