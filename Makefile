# Two entry points for a fresh machine: `make repro` and `make test` (see README.md).
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
# Extras to install (pyproject.toml): dev for tests; the scheduled retrain uses EXTRAS=s3.
# `make repro` needs none of them (about 30 s of a fresh install); a venv installed with extras
# serves it as it is.
EXTRAS ?= dev,ray
# The stamp is named by the content of the dependency declarations, not their mtime, so a
# venv restored from a CI cache into a fresh checkout counts as installed.
DEPS_HASH := $(shell cat pyproject.toml constraints.txt | sha256sum | cut -c1-16)
comma  := ,
STAMP  := $(VENV)/.installed-$(subst $(comma),+,$(EXTRAS))-$(DEPS_HASH)
PACKAGE := $(if $(EXTRAS),.[$(EXTRAS)],.)
export PYOPENGL_PLATFORM ?= egl
# Python writes the bytecode of what it imports into the venv (and __pycache__/, ignored by git and
# DVC), also where the environment says not to, as many CI images do: otherwise every process
# recompiles what it imports, every time.
unexport PYTHONDONTWRITEBYTECODE
# Stage commands say `python`: it must be the venv's.
export PATH := $(abspath $(VENV))/bin:$(PATH)

.PHONY: setup repro test bench clean-venv

setup: $(STAMP)
	@bash .ci/system-deps.sh

# Reinstall only when the dependency declarations (or the extras) change.
$(STAMP):
	@bash .ci/system-deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	bash .ci/install-venv.sh $(VENV) "$(PACKAGE)"
	@rm -f $(VENV)/.installed*
	@touch $@

repro:
	@if ls $(VENV)/.installed-*-$(DEPS_HASH) >/dev/null 2>&1; then bash .ci/system-deps.sh; \
	else $(MAKE) --no-print-directory setup EXTRAS=; fi
	$(VENV)/bin/dvc repro
	$(PY) -m scripts.scoreboard

# One test process per core (a third on 2 cores measured 891 s against 743: the long modules then
# share two cores three ways); each file runs in one process, the longest modules first.
TEST_WORKERS ?= auto

test: setup
	@bash .ci/system-deps.sh --test
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15

bench: setup
	@mkdir -p metrics
	@set -e; for b in $(filter-out __init__,$(basename $(notdir $(wildcard bench/*.py)))); do echo "== bench.$$b"; $(PY) -m bench.$$b; done

clean-venv:
	rm -rf $(VENV)
