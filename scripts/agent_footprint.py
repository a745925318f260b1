#!/usr/bin/env python3
"""The robot-agent binary's footprint: its size on disk and its peak resident memory while it
runs the 2-D scenario and the insertion scenario standalone (no learner: `--eval`, the policy
the agent starts with, `--ack-grace-s 0`).

    python3 scripts/agent_footprint.py [--bin target/release/robot-agent] [--episodes 20] [--repeats 5]

Prints one JSON object. Peak RSS is the child's `ru_maxrss` (getrusage), in MiB: every repeat's,
and their median.
"""
import argparse
import json
import os
import resource
import statistics
import subprocess
import sys


def peak_rss_mib(cmd):
    """Runs `cmd` in a fresh child process and returns its peak resident set size (MiB)."""
    # A wrapper process so RUSAGE_CHILDREN holds this one run only.
    wrapper = (
        "import resource, subprocess, sys\n"
        "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)\n"
        "if r.returncode != 0:\n"
        "    sys.stderr.write(r.stderr.decode(errors='replace')[-2000:])\n"
        "    sys.exit(r.returncode)\n"
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
    )
    out = subprocess.run([sys.executable, "-c", wrapper, *cmd], capture_output=True, text=True,
                         env={**os.environ, "RUST_LOG": "warn"})
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stderr}")
    return int(out.stdout.strip()) / 1024.0


def main():
    p = argparse.ArgumentParser()
    target = os.environ.get("CARGO_TARGET_DIR", "target")
    p.add_argument("--bin", default=os.path.join(target, "release", "robot-agent"))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args()
    common = ["run", "--eval", "--ack-grace-s", "0", "--episodes", str(a.episodes), "--seed", "1"]
    runs = {
        "sim2d": [a.bin, *common, "--adapter", "sim2d", "--prefix", "fp2d"],
        "insertion": [a.bin, *common, "--adapter", "insertion", "--prefix", "fpins"],
    }
    report = {
        "binary": os.path.abspath(a.bin),
        "binary_mib": os.path.getsize(a.bin) / (1 << 20),
        "episodes": a.episodes,
        "peak_rss_mib": {},
    }
    for name, cmd in runs.items():
        each = [peak_rss_mib(cmd) for _ in range(a.repeats)]
        report["peak_rss_mib"][name] = {"median": statistics.median(each), "each": each}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
