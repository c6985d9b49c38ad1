# composim: `make paper` reproduces the paper, `make test` runs the tests.
# Both create .venv and install the project on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install lock test lint paper paper-check paper-quick reference screenshot bench clean

install: $(STAMP)

# Every package at the exact version and hash of requirements.lock (the build backend too),
# then composim itself, editable, with nothing more resolved.
$(STAMP): requirements.lock pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --require-hashes --no-deps -r requirements.lock
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python -m pip check --quiet >/dev/null || $(BIN)/python -m pip check
	@touch $(STAMP)

# Resolve pyproject.toml's ranges (and the test extra) afresh into requirements.lock, with
# every file's hash, in a throwaway environment; then run `make test paper-check`.
LOCK_VENV := build/lock-venv
lock:
	rm -rf $(LOCK_VENV) && $(PYTHON) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/python -m pip install --quiet 'pip-tools==7.7.0'
	$(LOCK_VENV)/bin/pip-compile --quiet --extra test --all-build-deps --allow-unsafe \
	  --generate-hashes --strip-extras --no-emit-index-url --no-emit-find-links \
	  --output-file requirements.lock pyproject.toml
	rm -rf $(LOCK_VENV)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The test files run in parallel, one process per core (pytest-xdist); a file's tests
# share one process, so its module fixtures are built once. PYTHONDONTWRITEBYTECODE is
# cleared so that pytest's rewritten test modules are cached (in the ignored __pycache__/)
# instead of rewritten by every process of every run.
test: lint
	PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest -n auto --dist loadfile

paper: install
	$(BIN)/composim paper --out runs/paper --force

# The full run's results files against the reference numbers in runs/reference/paper/:
# byte-identical, or within the cross-machine tolerance (each number beyond it is named).
paper-check: paper
	$(BIN)/composim check runs/paper

paper-quick: install
	$(BIN)/composim paper --quick --out runs/paper-quick --force

# After a change that moves numbers (say which and why in its commit): the full and quick
# runs' results files become the reference, with the environment that made them.
reference: paper paper-quick
	$(BIN)/python -c "from sim.io.reference import write_reference as w; \
	  w('runs/paper', 'runs/reference/paper'); w('runs/paper-quick', 'runs/reference/quick')"

# The headless viewer needs a virtual screen and a CPU Vulkan driver (Debian packages).
SCREENSHOT_DEBS := xvfb xauth mesa-vulkan-drivers libvulkan1 libxkbcommon-x11-0

screenshot: install
	@missing=$$(for p in $(SCREENSHOT_DEBS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing $$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	fi
	bash viz/screenshot.sh

# bench_paper.py (make paper against another checkout) takes the two checkouts' paths.
bench: install
	$(BIN)/python benchmarks/bench_engine.py
	$(BIN)/python benchmarks/bench_core.py
	$(BIN)/python benchmarks/bench_recording.py
	$(BIN)/python benchmarks/bench_audit.py
	$(BIN)/python benchmarks/bench_sweep.py

clean:
	rm -rf $(VENV) build *.egg-info
