# The two commands of the README: `make demo` (the main job on the digital twin) and `make test`.
# Both run scripts/setup.sh first, so they work on a fresh machine.
.PHONY: setup demo test lint bench
export MUJOCO_GL ?= egl
VENV := .venv/bin

setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/drs demo --scripted --out runs/demo

test: setup
	$(VENV)/python -m pytest -q

lint: setup
	$(VENV)/ruff check common services drs_scan tests benchmarks

bench: setup
	$(VENV)/drs bench robot-io --json docs/bench/robot_io.json
