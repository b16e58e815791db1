# slamperf: every target does its own set-up and is safe to run again.
#   make demo   create .venv, install, run the demo job on the embedded demo data
#   make test   install, lint, start the real services (as root), run pytest
# Other targets: install (alias venv), lint, images, services-up, services-down, bench.

SHELL := /bin/bash
.SHELLFLAGS := -euo pipefail -c
.DEFAULT_GOAL := help

VENV    := .venv
PY      := $(VENV)/bin/python
PIP     := $(PY) -m pip
STAMP   := $(VENV)/.slamperf-install
SERVICES_DIR ?= $(or $(SLAMPERF_SERVICES_DIR),$(CURDIR)/.services)
# Torch first, from the local wheels this machine has, so the rest resolves against it.
TORCH   := torch==2.14.1 torchvision==0.29.1
# In CI the exact pins apply; the stamp covers them so a changed pin reinstalls.
ifeq ($(CI),true)
export PIP_CONSTRAINT := $(CURDIR)/.ci/constraints.txt
STAMP_INPUTS := pyproject.toml .ci/constraints.txt
else
STAMP_INPUTS := pyproject.toml
endif

.PHONY: help venv install lint images services-up services-down test demo bench

help:
	@sed -n '2,5p' Makefile | sed 's/^# \{0,1\}//'

venv: install

# Skipped when the stamp holds the hash of what was installed from. A lock per checkout,
# since several `make test` at once must not run pip over each other. python3-venv is the
# one Debian package a fresh Debian 12 lacks for `python3 -m venv`.
install:
	@want="$$(cat $(STAMP_INPUTS) | sha256sum | cut -d' ' -f1)"; \
	exec 8>"$${TMPDIR:-/tmp}/slamperf-install-$$(printf %s "$(CURDIR)" | sha256sum | cut -c1-12).lock"; \
	flock -w 1800 8 || { echo "install: another install holds the lock" >&2; exit 1; }; \
	if [[ -f $(STAMP) && "$$(cat $(STAMP))" == "$$want" ]]; then \
		echo "install: $(VENV) is up to date"; exit 0; fi; \
	start=$$SECONDS; \
	if [[ ! -x $(PY) ]]; then \
		if ! python3 -c 'import ensurepip' 2>/dev/null; then \
			echo "install: python3 -m venv needs Debian's python3-venv; installing it"; \
			apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q python3-venv; fi; \
		python3 -m venv $(VENV); fi; \
	echo "install: $(TORCH) into $(VENV)"; $(PIP) install -q $(TORCH); \
	echo "install: slamperf[dev] (editable)"; $(PIP) install -q -e '.[dev]'; \
	echo "$$want" > $(STAMP); \
	echo "install: done in $$((SECONDS - start)) s"

# mypy reads its files and settings from pyproject.toml's [tool.mypy].
lint: install
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

services-up:
	SLAMPERF_SERVICES_DIR=$(SERVICES_DIR) bash tests/services/start.sh

services-down:
	SLAMPERF_SERVICES_DIR=$(SERVICES_DIR) bash tests/services/stop.sh

# The SLAM images (ORB-SLAM2, A-LOAM, the project's own) built with podman from the local
# base and the pinned sources in ../shared/vendor; each is skipped when its inputs are unchanged.
IMAGES ?= orbslam2 loam project
images:
	bash docker/build.sh $(IMAGES)

# pytest exit 5 means nothing was collected: a broken suite, never a pass.
test: install lint services-up
	@rc=0; $(VENV)/bin/pytest -q $(PYTEST_ARGS) || rc=$$?; \
	if [[ $$rc == 5 ]]; then echo "test: pytest collected no tests; failing" >&2; exit 1; fi; \
	exit $$rc

demo: install
	bash scripts/demo.sh

# Each benchmark prints its figures and writes results/bench/<name>.json itself.
bench: install services-up
	@set -a; [[ -f $(SERVICES_DIR)/env ]] && source $(SERVICES_DIR)/env; set +a; \
	shopt -s nullglob; files=(benchmarks/bench_*.py); \
	if (( $${#files[@]} == 0 )); then echo "bench: no benchmarks/bench_*.py yet"; exit 0; fi; \
	failed=(); for f in "$${files[@]}"; do \
		echo "== $$f"; $(PY) "$$f" || failed+=("$$f"); done; \
	if (( $${#failed[@]} )); then echo "bench: failed: $${failed[*]}" >&2; exit 1; fi
