# Digital Clay — the two commands of the README, plus the benchmark.
#
#   make demo   scripted scenario on the simulated device (plots + recording in out/demo)
#   make test   every test: Rust format/lint/unit/property tests, then the Python suite
#   make bench  twin throughput against the numpy baseline
#
# Each target sets up what it needs (.venv, Python dependencies, the Rust extension) and is
# idempotent: the stamps in .stamps/ rebuild only what changed.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMPS := .stamps
RUST_SOURCES := $(shell find crates -name '*.rs' -o -name Cargo.toml) Cargo.toml $(wildcard Cargo.lock)
PY_SOURCES := $(shell find python -name '*.py')

.PHONY: demo test bench rust-test py-test setup clean

$(STAMPS)/venv:
	@mkdir -p $(STAMPS)
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	@touch $@

$(STAMPS)/install: $(STAMPS)/venv pyproject.toml $(RUST_SOURCES)
	$(VENV)/bin/pip install --quiet -e '.[dev]'
	@touch $@

setup: $(STAMPS)/install

demo: setup
	$(VENV)/bin/dclay demo --out out/demo

rust-test:
	cargo fmt --all --check
	cargo clippy --workspace --all-targets --release -- -D warnings
	cargo test --workspace --exclude clay-py --release

py-test: setup
	$(PY) -m pytest -q

test: rust-test py-test

bench: setup
	$(PY) -m digital_clay.bench

clean:
	rm -rf $(STAMPS) $(VENV) target out
