# Everything a newcomer needs: `make run` and `make test` set up on first use.
# Re-running costs nothing: each step leaves a stamp and is redone only when
# its inputs change.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
BPP    := $(VENV)/bin/bpp
STAMP  := $(VENV)/.bpp-installed
VULKAN := $(VENV)/.vulkan-ready
CHROMIUM := $(VENV)/.chromium-ready
KERNELS := $(VENV)/.kernels-built
CONFIG ?= configs/wahba_sac_bpp.yaml
ACTORS ?= 2
ROUTER ?= tcp/127.0.0.1:7447
RUNS   ?= runs
NAME   := $(basename $(notdir $(CONFIG)))
# Each `make run` is a new run, $(RUNS)/<config name>-<date>-<time>; earlier runs are kept.
RUN_ID ?= $(NAME)-$(shell date +%Y%m%d-%H%M%S)
# The newest run of CONFIG that `make run` started: <name>-YYYYmmdd-HHMMSS, which sorts as text.
D := [0-9]
STARTED = $(wildcard $(RUNS)/$(NAME)-$(D)$(D)$(D)$(D)$(D)$(D)$(D)$(D)-$(D)$(D)$(D)$(D)$(D)$(D))
LAST_RUN = $(notdir $(lastword $(sort $(STARTED))))
# pyproject.toml's requires-python.
PY_SUPPORTED := import sys; sys.exit(not (3, 11) <= sys.version_info[:2] < (3, 13))

.PHONY: setup run train resume test test-fast lint ruff typecheck bench clean

setup: $(STAMP) $(VULKAN) $(CHROMIUM) $(KERNELS)

# The interpreter is checked before a venv is made from it. torch comes first,
# pinned to the CPU build on local disk; an unpinned torch would pull a
# multi-GB CUDA build.
$(STAMP): pyproject.toml
	@interp=$(PY); test -x $(PY) || interp=$(PYTHON); \
	$$interp -c '$(PY_SUPPORTED)' 2>/dev/null || { \
	    version=$$($$interp --version 2>/dev/null) || version="not found"; \
	    echo "error: bpp needs Python 3.11 or 3.12 (pyproject.toml: requires-python >=3.11,<3.13)," \
	        "but '$$interp' is $$version." >&2; \
	    echo "Install Python 3.11 or 3.12 and name it, e.g. 'make PYTHON=python3.12 run'" \
	        "(after 'make clean' if $(VENV) was made with another one)." >&2; \
	    exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[all]"
	touch $@

# SAPIEN needs a Vulkan device even when nothing is rendered. Where the script
# cannot install one (not root, not Debian 12) it warns and exits 3, and the
# setup goes on without the simulator: Wahba runs and the ManiSkill tests
# skip. That outcome is not stamped, so the next make checks again. Any other
# failure stops the setup, and in CI (CI=true) so does exit 3's case.
$(VULKAN): scripts/setup_vulkan.sh $(STAMP)
	@bash scripts/setup_vulkan.sh $(PY); status=$$?; \
	if [ $$status -eq 0 ]; then touch $@; elif [ $$status -ne 3 ]; then exit $$status; fi

# The dashboard's real-browser test drives Debian's chromium through Playwright.
# Where the script cannot install it (not root, not Debian) it warns and exits
# 3, the setup goes on and that test skips; as with Vulkan, that outcome is not
# stamped, and in CI (CI=true) it fails the setup.
$(CHROMIUM): scripts/setup_chromium.sh $(STAMP)
	@bash scripts/setup_chromium.sh; status=$$?; \
	if [ $$status -eq 0 ]; then touch $@; elif [ $$status -ne 3 ]; then exit $$status; fi

# The C++ kernels (bpp/kernels) compile in a few seconds each; building them
# here keeps that out of the first training step. Without a compiler bpp
# falls back to pure torch, so a failed build does not stop the setup; it is
# not stamped either, so the next make tries again.
$(KERNELS): $(wildcard bpp/kernels/*.cpp) $(STAMP)
	@if $(PY) -m bpp.kernels; then touch $@; else \
	    echo "warning: C++ kernels unavailable; bpp uses its pure-torch paths" >&2; fi

# The service as users meet it: a router, a learner and $(ACTORS) actors on this host,
# and a dashboard process that records the run in $(RUNS)/<run>/dashboard.rrd.
run: setup
	$(BPP) launch --actors $(ACTORS) --router $(ROUTER) --config $(CONFIG) \
	    --set output_dir=$(RUNS) --set run_id=$(RUN_ID)

# The same training in one process (deterministic: the same config gives the same numbers).
train: setup
	$(BPP) train --config $(CONFIG) --set output_dir=$(RUNS) --set run_id=$(RUN_ID)

# Continue the newest `make run` (or `make train`) of CONFIG from its latest checkpoint.
resume: setup
	@test -n "$(LAST_RUN)" || { \
	    echo "error: no run of $(CONFIG) in $(RUNS)/ to resume; 'make run' starts one" >&2; exit 2; }
	$(BPP) launch --actors $(ACTORS) --router $(ROUTER) --config $(CONFIG) \
	    --set output_dir=$(RUNS) --set run_id=$(LAST_RUN) --resume

test: setup
	$(PY) -m pytest

# Everything but the tests marked slow (learning runs, multi-process tests of over 20 s)
# and sim (ManiSkill on SAPIEN).
test-fast: setup
	$(PY) -m pytest -m "not slow and not sim"

# What .pre-commit-config.yaml runs too: ruff's lint rules, its formatter (the Python
# blocks of the Markdown files included) and mypy on bpp/ and services/ (pyproject.toml).
lint: ruff typecheck

ruff: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: setup
	$(PY) -m mypy

bench: setup
	$(PY) benchmarks/normalizer.py
	$(PY) benchmarks/sampler.py
	$(PY) benchmarks/envs.py
	$(PY) benchmarks/action_cost.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
