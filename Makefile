# composim: `make paper` reproduces the paper, `make test` runs the tests.
# Both create .venv and install the project on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint paper paper-check paper-quick screenshot bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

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

# The full run's results files, byte for byte, against the hashes pinned in runs/paper.sha256.
paper-check: paper
	cd runs/paper && sha256sum --check --quiet ../paper.sha256 && echo "paper results: identical to runs/paper.sha256"

paper-quick: install
	$(BIN)/composim paper --quick --out runs/paper-quick --force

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
