# Entry points for people and CI. Everything runs from the repo's own .venv (make setup).
#
#   make setup   create/update .venv (idempotent; a stamp makes the second run instant)
#   make test    setup + ruff check + the whole pytest suite (2 workers), the ament index at .venv
#   make test-stress  the timing-sensitive modules beside a CPU hog on every core, 3 times
#   make lint    ruff check
#   make format  ruff format
#   make bench   setup + every bench/*.py
#   make colcon  colcon build of ros2_ws (build/, install/, log/ under ros2_ws/)
#   make demo    the main job: paper scenario over ROS, recorded to bags/, with its report
#   make freeze  rewrite requirements/constraints.txt from .venv
#   make clean   remove build outputs (keeps .venv)

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help

VENV := $(CURDIR)/.venv
PY := $(VENV)/bin/python

# What `source install/setup.bash` would give on a full ROS install, for our pip-installed one:
# the ament index lives under the venv prefix. Only the venv is searched, so a sourced
# /opt/ros/jazzy cannot mix its packages in.
export AMENT_PREFIX_PATH := $(VENV)
export PATH := $(VENV)/bin:$(PATH)
# Keep DDS discovery on this machine (Jazzy's knob); tests must not talk to other hosts.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: help setup test test-stress lint format bench colcon demo freeze clean

help:
	@sed -n '3,13p' Makefile | sed 's/^# //'

setup:
	@bash scripts/setup_env.sh

# Two workers (pytest-xdist, a module per worker at a time), then the `serial` tests alone.
TEST_WORKERS ?= 2
test: setup
	$(VENV)/bin/ruff check --quiet .
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile -m 'not serial' $(PYTEST_ARGS)
	$(PY) -m pytest -m serial $(PYTEST_ARGS)

# STRESS_RUNS=1 for one run (CI); scripts/stress.py --help for the modules and the hogs.
test-stress: setup
	$(PY) scripts/stress.py $(STRESS_ARGS)

lint: setup
	$(VENV)/bin/ruff check .

format: setup
	$(VENV)/bin/ruff format .

bench: setup
	@shopt -s nullglob; files=(bench/*.py); \
	if [[ $${#files[@]} -eq 0 ]]; then echo 'bench: no bench/*.py yet'; exit 0; fi; \
	for f in "$${files[@]}"; do echo "== $$f"; $(PY) "$$f"; done

colcon: setup
	cd ros2_ws && $(VENV)/bin/colcon build

# The main job: the paper's scenario over the ROS graph, open and closed loop, plant,
# controller and recorder composed in one process, recorded to bags/ and reported
# (--overwrite: a second `make demo` replaces the first one's bags once its runs are complete).
demo: setup
	$(VENV)/bin/timo demo --out bags --overwrite

freeze: setup
	$(PY) scripts/freeze_constraints.py > requirements/constraints.txt

clean:
	rm -rf ros2_ws/build ros2_ws/install ros2_ws/log .pytest_cache .ruff_cache
	find . -path ./.venv -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +
