# Two commands for a new user: `make demo` and `make test`. Both set everything up first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.setup-stamp
# glibc's allocator returns every large tensor to the OS and page-faults it afresh;
# keeping big blocks in the heap makes the torch rasteriser up to ~2x faster (README).
export MALLOC_MMAP_MAX_ := 0
export MALLOC_TRIM_THRESHOLD_ := 17179869184
export MALLOC_ARENA_MAX := 1
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export DO_NOT_TRACK := 1

.PHONY: setup browser test demo bench clean gpu-check

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

# The report test checks the HTML page in headless Chromium (Debian package); best effort.
browser:
	@command -v chromium >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 \
	  && apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
	  || echo "chromium is not installed: the report's browser test will be skipped"

# pytest options: two pytest-xdist workers where there are 2+ cores (a module's tests stay on one
# worker, the campaign modules all on the same one: tests/conftest.py); PYTEST_ARGS= for one process
PYTEST_ARGS ?= $(if $(filter 1,$(shell nproc 2>/dev/null || echo 1)),,-n 2 --dist loadgroup)

test: setup browser
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

demo: setup
	$(BIN)/oscd demo

bench: setup
	$(BIN)/oscd bench raster --json out/bench_raster.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

# For a maintainer with a CUDA GPU: gsplat vs torch agreement, bench raster on CUDA, the
# online loop at 1008x560 and the gpu training preset, one table (< 10 min). Without a GPU
# it prints one line and fails.
gpu-check: setup
	$(BIN)/python scripts/gpu_check.py --json out/gpu_check.json
