# Set-up and entry points. `make demo` and `make test` each create .venv and install everything
# (including the Debian libraries open3d needs) on a fresh Debian machine with Python 3.11.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DEBIAN_PKGS := libusb-1.0-0 libgomp1 g++ chromium chromium-driver
OUT ?= out/arena

.PHONY: demo test lint bench results system-deps clean

$(STAMP): pyproject.toml setup.py src/linesam/_native/bayes_tree_destructor.cpp
	@$(MAKE) --no-print-directory system-deps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	$(BIN)/python -c "import linesam, gtsam, open3d, numpy, scipy, matplotlib"
	$(BIN)/python -c "import linesam.bayes_tree_patch as p; print('Bayes-tree destructor:', p.enable('the install check')); print('in use:', p.status())"
	touch $(STAMP)
	@echo "linesam is installed in $(BIN); put it on PATH with:  . $(BIN)/activate"

system-deps:
	@missing=""; for p in $(DEBIAN_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq $$missing; \
	fi

demo: $(STAMP)
	$(BIN)/linesam run --out $(OUT)

test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/lint-imports --no-cache
	$(BIN)/pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_arena.py
	$(BIN)/python benchmarks/bench_slam.py
	$(BIN)/python benchmarks/bench_smoothers.py

# every docs/results-*.md from one fresh run each (commit and config digest stated in each)
results: $(STAMP)
	$(BIN)/python scripts/make_results.py

clean:
	rm -rf $(VENV) out build src/linesam/_native/*.so
