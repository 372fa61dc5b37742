# Two commands on a fresh machine with python3 (venv, pip), gcc and make:
#   make demo   - create .venv, install, run the comparison of the three controllers
#   make test   - create .venv, install, run the quick tier of the tests on every CPU (a few minutes)
#   make test-all - the same, every test but the socketcan ones: the quick tier and the slower one
#                 (the marker full: whole scenarios, real-time runs, benchmarks, the soak); CI runs it
#   make lint   - ruff (lint and format check) and mypy (types), configured in pyproject.toml
#   make test-vcan - the socketcan tests on vcan0: natively, or in a VM with Debian's kernel
#   make check-install - the robot's install (no extras) in a fresh venv, run against the simulator
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed
OUT    ?= out

.PHONY: demo test test-all test-vcan lint format venv clean check-install

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/twip demo --plot $(OUT)

# pytest-xdist workers: auto is one per CPU; PYTEST_N=0 runs the tests in this one process
PYTEST_N ?= auto
# the socketcan tests are make test-vcan's; the slower tier (the marker full) is make test-all's.
# The tests that count the process's allocated blocks (one_process) run after, in one process:
# an xdist worker's channel thread allocates while a test runs.
test: $(STAMP)
	$(PY) -m pytest -q -n $(PYTEST_N) -m "not full and not socketcan and not one_process"
	$(PY) -m pytest -q -p no:xdist -m "one_process and not full and not socketcan"

test-all: $(STAMP)
	$(PY) -m pytest -q -n $(PYTEST_N) -m "not socketcan and not one_process"
	$(PY) -m pytest -q -p no:xdist -m "one_process and not socketcan"

# VCAN_SET=ci: without the long tests (CI); all: every socketcan test (default)
VCAN_SET ?= all
test-vcan: $(STAMP)
	$(PY) -m tools.dev.vcan_tests --set $(VCAN_SET)

# the firmware-only install (no extras) in a fresh venv, and that firmware against the simulator
check-install: $(STAMP)
	$(PY) -m tools.dev.check_install

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

format: $(STAMP)
	$(PY) -m ruff check --fix .
	$(PY) -m ruff format .

# what the product writes here (out/: make demo's figures and out/runs/; runs/: twip run, compare,
# faults, soak; campaign-out/: twip campaign) and the venv
clean:
	rm -rf $(VENV) $(OUT) runs campaign-out .pytest_cache .hypothesis MUJOCO_LOG.TXT
