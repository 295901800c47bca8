# Everything a newcomer needs: `make run` and `make test` set up on first use.
# Re-running costs nothing: each step leaves a stamp and is redone only when
# its inputs change.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.bpp-installed
VULKAN := $(VENV)/.vulkan-ready
KERNELS := $(VENV)/.kernels-built
CONFIG ?= configs/wahba_sac_bpp.yaml
# Each `make run` is a new run (runs/<RUN_ID>); earlier runs are kept.
RUN_ID ?= $(basename $(notdir $(CONFIG)))-$(shell date +%Y%m%d-%H%M%S)

.PHONY: setup run test lint bench clean

setup: $(STAMP) $(VULKAN) $(KERNELS)

# torch first, pinned to the CPU build on local disk; an unpinned torch would
# pull a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[all]"
	touch $@

# SAPIEN needs a Vulkan device even when nothing is rendered.
$(VULKAN): scripts/setup_vulkan.sh $(STAMP)
	bash scripts/setup_vulkan.sh $(PY)
	touch $@

# The C++ kernels (bpp/kernels) compile in a few seconds each; building them
# here keeps that out of the first training step. Without a compiler bpp
# falls back to pure torch, so a failed build does not stop the setup.
$(KERNELS): $(wildcard bpp/kernels/*.cpp) $(STAMP)
	$(PY) -m bpp.kernels || echo "warning: C++ kernels unavailable; bpp uses its pure-torch paths"
	touch $@

run: setup
	$(VENV)/bin/bpp train --config $(CONFIG) --set run_id=$(RUN_ID)

test: setup
	$(PY) -m pytest

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(PY) benchmarks/normalizer.py
	$(PY) benchmarks/sampler.py
	$(PY) benchmarks/envs.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
