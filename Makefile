# Digital Clay — the two commands of the README, plus the benchmark.
#
#   make demo   the simulated 5x5 device with the browser UI at http://127.0.0.1:8765/ (Ctrl-C stops)
#   make test   every test: Rust format/lint/unit/property tests, then the Python suite (API and
#               browser tests included)
#   make bench  twin throughput against the numpy baseline
#   make web    build the browser UI into the Python package
#   make wheel  the installable wheel (abi3, manylinux2014 x86-64) and the sdist, in dist/
#   make docs   the documentation site in site/ (open site/index.html); fails on any warning
#
# Each target sets up what it needs (.venv, Python dependencies, the Rust extension, the UI
# bundle, Debian's chromium for the browser tests) and is idempotent: the stamps in .stamps/
# rebuild only what changed.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMPS := .stamps
RUST_SOURCES := $(shell find crates -name '*.rs' -o -name Cargo.toml) Cargo.toml $(wildcard Cargo.lock)
PY_SOURCES := $(shell find python -name '*.py')
WEB_SOURCES := $(shell find web/src -type f) web/package.json web/package-lock.json web/build.mjs web/tsconfig.json
UI_BUNDLE := python/digital_clay/server/static/index.html
# Root installs system packages itself; anyone else through sudo.
SUDO := $(shell [ "$$(id -u)" -eq 0 ] || echo sudo)

.PHONY: demo test bench rust-test py-test setup web wheel docs clean

$(STAMPS)/venv:
	@mkdir -p $(STAMPS)
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	@touch $@

$(STAMPS)/install: $(STAMPS)/venv pyproject.toml $(RUST_SOURCES)
	$(VENV)/bin/pip install --quiet -e '.[dev]'
	@touch $@

setup: $(STAMPS)/install

$(UI_BUNDLE): $(WEB_SOURCES)
	cd web && npm ci --no-audit --no-fund --loglevel=error && npm run build
	@touch $@

web: $(UI_BUNDLE)

# Debian's chromium drives the browser tests (Playwright never downloads a browser here).
$(STAMPS)/chromium:
	@mkdir -p $(STAMPS)
	test -x /usr/bin/chromium || { $(SUDO) apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium; }
	@touch $@

# One wheel for every CPython >= 3.10 on Linux x86-64 with glibc 2.17 or newer (manylinux2014; zig,
# from the venv, links it against that glibc), carrying the extension, the UI bundle and the
# device files; the sdist builds the same wheel with a Rust toolchain.
WHEEL_BUILD := build --release --zig --compatibility manylinux2014
wheel: setup web
	rm -f dist/digital_clay-*
	PATH="$(CURDIR)/$(VENV)/bin:$$PATH" $(VENV)/bin/maturin $(WHEEL_BUILD) --out dist
	$(VENV)/bin/maturin sdist --out dist
	@ls -l dist

# The guides (docs/*.md), the Python API from the docstrings, the CLI, device-file, HTTP and
# WebSocket references generated from the sources, and the crates' rustdoc under rust/.
docs: setup
	RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --workspace --release
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

demo: setup web
	$(VENV)/bin/dclay demo

rust-test:
	cargo fmt --all --check
	cargo clippy --workspace --all-targets --release -- -D warnings
	cargo test --workspace --exclude clay-py --release

py-test: setup web $(STAMPS)/chromium
	$(PY) -m pytest -q

test: rust-test py-test

# numpy's OpenBLAS threads spin after each call and would take the second core from the loop's.
bench: setup
	OPENBLAS_NUM_THREADS=1 $(PY) -m digital_clay.bench

clean:
	rm -rf $(STAMPS) $(VENV) target out dist site web/node_modules python/digital_clay/server/static
