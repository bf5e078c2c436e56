# The two commands a user needs: `make demo` and `make test`. Each sets itself up on a fresh machine.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_output

.PHONY: setup demo test lint bench clean browser gpu-wheels lock

setup: $(STAMP)

# Reproducible: every package at the version constraints.txt pins (pyproject.toml itself states ranges).
# torch/torchvision go first, so that pip takes the pinned build (from a local wheel cache where there is
# one) before resolving anything else.
# torch's CUDA build and its libraries take about 6 GiB in .venv: say so up front rather than let pip die
# half-way with "No space left on device".
NEED_GIB := 7
$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || { \
	  free=$$(df -Pk . | awk 'NR==2 {print int($$4 / 1048576)}'); \
	  [ "$$free" -ge $(NEED_GIB) ] || { echo "setup needs about $(NEED_GIB) GiB free here for .venv" \
	    "(torch 2.14.1 and its CUDA libraries); $$(pwd) has $$free GiB: free some space and run make again" >&2; exit 1; }; }
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-cache-dir -c constraints.txt torch torchvision
	$(BIN)/python -m pip install --quiet --no-cache-dir -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/dynadepth demo -o $(DEMO_OUT)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/mypy

# Two worker processes (pytest-xdist), handed one test at a time, the slow ones first: most tests keep one
# core busy at most (one-thread runs, child processes, Ray), so two at once halve the suite's time on 2 cores.
# TEST_WORKERS=auto uses every core; TEST_WORKERS=0 runs the tests in this process, one after the other.
TEST_WORKERS ?= 2
test: $(STAMP) lint browser
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --maxschedchunk 1

# The report test opens WS/report.html in headless Chromium (Debian packages chromium, chromium-driver).
# As root, or under CI=true with password-less sudo, it is installed; otherwise the test is skipped with a message.
browser:
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null || { \
	  if [ "$$(id -u)" = 0 ]; then as_root=""; elif [ "$$CI" = true ] && sudo -n true 2>/dev/null; then as_root=sudo; \
	  else as_root=none; fi; \
	  if [ "$$as_root" != none ] && command -v apt-get >/dev/null; then \
	    echo "installing headless Chromium for the report test (apt-get install chromium chromium-driver)"; \
	    $$as_root apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$as_root apt-get install -y -qq \
	      chromium chromium-driver >/dev/null; \
	  else \
	    echo "note: chromium and chromedriver not found; the report test will be skipped" \
	      "(sudo apt-get install chromium chromium-driver to run it)"; \
	  fi; }

# Re-pin constraints.txt from the current .venv (after changing a range in pyproject.toml and installing).
lock: $(STAMP)
	{ echo "# The exact set of packages that \`make setup\` installs (Python 3.11, Linux x86-64): pip install -c constraints.txt."; \
	  echo "# Regenerate with \`make lock\` after changing pyproject.toml's ranges. Package metadata itself pins nothing."; \
	  $(BIN)/python -m pip freeze --exclude-editable | grep -viE '^dynadepth'; } > constraints.txt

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
