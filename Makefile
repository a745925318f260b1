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
## One compilation serves clippy and the tests: the workspace's crates are compiled by
## clippy-driver (what `cargo clippy` does, as `RUSTC_WORKSPACE_WRAPPER`, with `-D warnings`
## as cargo-clippy passes it), so the lints run while the test binaries are built, instead of a
## second, check-only build of every dependency. `--all-targets` lints the benches and examples too.
LINTED := RUSTC_WORKSPACE_WRAPPER="$$(command -v clippy-driver)" CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
test: setup
	@$(ENV) cargo fmt --all --check
	@$(ENV) $(LINTED) cargo test --release --workspace --all-targets --no-run
	@$(ENV) $(LINTED) cargo test --release --workspace --no-fail-fast

## The lints alone (a check-only build; `make test` runs them as part of its build).
lint:
	@$(ENV) cargo clippy --release --workspace --all-targets -- -D warnings

fmt:
	@$(ENV) cargo fmt --all
