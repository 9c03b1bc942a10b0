# The two commands of the README: `make demo` (the main job on the digital twin) and `make test`.
# Both run scripts/setup.sh first, so they work on a fresh machine.
.PHONY: setup setup-browser demo test test-faults lint bench
# Process-level fault tests (services killed/stopped mid-scan, two hosts in network namespaces):
# timing-sensitive on a loaded 2-core machine, run on their own with `make test-faults`.
# (test_safety_stream.py is back in `make test` since 2026-12-18: docs/faults.md, finding 7.)
SYSTEM_FAULTS := tests/faults/test_system_faults.py tests/faults/test_twohost.py tests/faults/test_perception_faults.py
export MUJOCO_GL ?= egl
VENV := .venv/bin

setup:
	@bash scripts/setup.sh

# the console's browser tests (pytest -m browser) need Chromium: only `make test` installs it
setup-browser:
	@bash scripts/setup.sh --browser

demo: setup
	$(VENV)/drs demo --out runs/demo

test: setup-browser
	$(VENV)/python -m pytest -q $(foreach f,$(SYSTEM_FAULTS),--ignore=$(f))

test-faults: setup
	$(VENV)/python -m pytest -q $(wildcard $(SYSTEM_FAULTS))

lint: setup
	$(VENV)/ruff check common services drs_scan tests benchmarks
	$(VENV)/mypy common services drs_scan

bench: setup
	$(VENV)/drs bench robot-io --json docs/bench/robot_io.json
