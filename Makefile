# The two commands a user needs: `make demo` and `make test`. Each sets itself up on a fresh machine.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_output

.PHONY: setup demo test lint bench clean browser gpu-wheels

setup: $(STAMP)

# torch/torchvision are pinned (pyproject.toml); installing them first keeps pip from resolving another build.
# torch's CUDA build and its libraries take about 6 GiB in .venv: say so up front rather than let pip die
# half-way with "No space left on device".
NEED_GIB := 7
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || { \
	  free=$$(df -Pk . | awk 'NR==2 {print int($$4 / 1048576)}'); \
	  [ "$$free" -ge $(NEED_GIB) ] || { echo "setup needs about $(NEED_GIB) GiB free here for .venv" \
	    "(torch 2.14.1 and its CUDA libraries); $$(pwd) has $$free GiB: free some space and run make again" >&2; exit 1; }; }
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-cache-dir torch==2.14.1 torchvision==0.29.1
	$(BIN)/python -m pip install --quiet --no-cache-dir -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/dynadepth demo -o $(DEMO_OUT)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

test: $(STAMP) lint browser
	$(BIN)/python -m pytest -q

# The report test opens WS/report.html in headless Chromium (Debian packages chromium, chromium-driver).
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
browser:
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null || { \
	  echo "installing headless Chromium for the report test (apt-get install chromium chromium-driver)"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq \
	    chromium chromium-driver >/dev/null; }

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_synth.py
	$(BIN)/python benchmarks/bench_method.py
	$(BIN)/python benchmarks/bench_cost.py
	$(BIN)/python benchmarks/bench_clip.py
	$(BIN)/python benchmarks/bench_video.py
	$(BIN)/python benchmarks/bench_eval.py

# Wheels for benchmarks/gpu_check.sh on a GPU machine without a package index (Python 3.12 there).
gpu-wheels: $(STAMP)
	$(BIN)/python -m pip download --quiet --only-binary=:all: --no-deps --python-version 3.12 \
	  --platform manylinux_2_28_x86_64 -d .gpu_wheels "av>=14.1" "pycolmap>=4.0"

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .ruff_cache
