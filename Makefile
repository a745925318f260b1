# The two commands of the README. Each installs what is missing first (scripts/setup.sh is
# idempotent and quick when everything is present) and sets the build/run environment itself
# (scripts/env.sh), so nothing needs to be exported by hand.
SHELL := /bin/bash
ENV := source scripts/env.sh &&

.PHONY: demo test setup build lint bench fmt

setup:
	@bash scripts/setup.sh

build: setup
	@$(ENV) cargo build --release --workspace --bins

## The main job: see README.md.
demo: setup
	@$(ENV) bash scripts/demo.sh

## Every check CI runs: formatting, clippy with warnings denied, all tests (release profile).
test: setup
	@$(ENV) cargo fmt --all --check
	@$(ENV) cargo clippy --release --workspace --all-targets -- -D warnings
	@$(ENV) cargo test --release --workspace --no-fail-fast

fmt:
	@$(ENV) cargo fmt --all
