# lumos developer entry points. `make run` and `make test` each do the whole set-up first
# (Python virtualenv with pinned packages, Rust release build); re-running is cheap.
SHELL := /bin/bash
VENV  := .venv
PY    := $(VENV)/bin/python
BIN   := target/release/lumos
# tch (later crates) links the libtorch of the venv's torch wheel.
export LIBTORCH_USE_PYTORCH := 1
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)

.PHONY: setup gl-deps build run test test-rust test-python bench clean-shm

setup: gl-deps $(VENV)/.installed build

# Offscreen rendering on the CPU (pixelcartpole): OSMesa, Debian package libosmesa6.
gl-deps:
	@command -v dpkg >/dev/null || { echo "no dpkg here: install OSMesa (libOSMesa.so.8) yourself"; exit 0; }; \
	dpkg -s libosmesa6 >/dev/null 2>&1 || { S=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$S apt-get update -qq && $$S apt-get install -y -qq libosmesa6; }

$(VENV)/.installed: requirements.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip check
	touch $@

build: $(VENV)/.installed
	cargo build --release --workspace --all-targets

## The main job: calibrate the default task (RotatedHalfCheetah) with LUMOS-LIN, spending
## the paper's target budget (90k samples) on 1000 rollouts of 90 steps (docs/CALIBRATION.md).
run: setup
	$(BIN) calibrate --task rotated-halfcheetah --rollouts 1000 --horizon 90 --source-rollouts 10000

## All tests: Rust unit + integration tests, Python tests, end-to-end tests.
test: setup test-rust test-python

test-rust:
	cargo test --release --workspace

test-python:
	LUMOS_BIN=$(CURDIR)/$(BIN) $(PY) -m pytest -q --durations=25 sim_bridge/tests tests

bench: setup
	$(PY) sim_bridge/scripts/bench_calibrate.py

# Shared-memory segments of crashed runs (iceoryx2 also cleans dead nodes at start).
clean-shm:
	rm -f /dev/shm/iox2_* /tmp/iceoryx2/* 2>/dev/null || true
