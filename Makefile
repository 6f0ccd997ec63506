# Two commands on a fresh machine: `make demo` and `make test`.
# Both create .venv if it is absent and install what they need from the package registries.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# Re-install when the dependency list changes.
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml sim/pyproject.toml | cksum | cut -d' ' -f1)
EXTRAS ?= train,bench,dev,ros2,deploy
DEMO_ARGS ?=

.PHONY: demo test bench venv clean-venv help

help:
	@echo "make demo   - set up .venv and run the daemon demo: 60 s on the synthetic rig (see README)"
	@echo "make test   - set up .venv and run the test suite"
	@echo "make bench  - set up .venv and run the benchmark suite (edge-bench run)"

$(STAMP): pyproject.toml sim/pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	@# torch first, pinned: it is a CPU build on this machine's disk; a bare `torch` would pull CUDA.
	$(BIN)/python -m pip install --quiet "torch==2.13.0"
	$(BIN)/python -m pip install --quiet -e ".[$(EXTRAS)]" -e ./sim
	@rm -f $(VENV)/.installed-*
	@touch $@

# `make demo` needs only the robot runtime and the simulator: no torch (a fresh machine is ready in
# about a minute). `make test` installs everything into the same .venv.
DEMO_STAMP := $(VENV)/.demo-installed-$(shell cat pyproject.toml sim/pyproject.toml | cksum | cut -d' ' -f1)

$(DEMO_STAMP): pyproject.toml sim/pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e . -e ./sim
	@rm -f $(VENV)/.demo-installed-*
	@touch $@

venv: $(STAMP)

demo: $(DEMO_STAMP)
	@# The on-robot daemon for 60 s on the synthetic rig with the committed demo bundle (docs/daemon.md).
	$(BIN)/python -m edge.demo --duration 60 $(DEMO_ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=25

bench: $(STAMP)
	$(BIN)/edge-bench run

clean-venv:
	rm -rf $(VENV)
