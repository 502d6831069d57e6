# lowdim: one command each. `make test` creates the virtual environment when missing.
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
export LOWDIM_MOCAP_DIR ?= $(abspath ../shared/mocap)

.PHONY: venv test lint format bench-io bench-optimizer bench-dynamics bench-synthesis bench-stage2 bench-sqp bench-synthesis-ipopt bench-groundtruth bench-groundtruth-runs bench-turns bench-dimensions bench-batch bench-phases bench-service serve studio clean

$(BIN)/lowdim: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(BIN)/lowdim

venv: $(BIN)/lowdim

# three.js's BVHLoader, which the interop tests load written files with.
tests/js/node_modules/three: tests/js/package.json tests/js/package-lock.json
	npm ci --prefix tests/js --no-audit --no-fund --loglevel=error
	touch $@

# The studio's bundle (Vite + TypeScript + three.js), served by the API at /.
STUDIO_SOURCES := $(wildcard studio/src/*) studio/index.html studio/vite.config.ts studio/tsconfig.json
studio/dist/index.html: studio/package.json studio/package-lock.json $(STUDIO_SOURCES)
	npm ci --prefix studio --no-audit --no-fund --loglevel=error
	npm run --prefix studio build
	touch $@

studio: studio/dist/index.html

serve: venv studio
	$(BIN)/lowdim serve --host 127.0.0.1 --port 8000 --data-dir var

# Test files are spread over TEST_WORKERS processes (pytest-xdist), one file per process
# at a time so that a module's fixtures are built once; one torch thread each.
TEST_WORKERS ?= 2
test: venv tests/js/node_modules/three studio
	OMP_NUM_THREADS=1 $(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile

lint: venv
	$(BIN)/ruff check solver schemas service tests bench
	$(BIN)/ruff format --check solver schemas service tests bench
	$(BIN)/mypy solver schemas service

format: venv
	$(BIN)/ruff format solver schemas service tests bench
	$(BIN)/ruff check --fix solver schemas service tests bench

bench-io: venv
	$(BIN)/python -m bench.io

bench-optimizer: venv
	$(BIN)/python -m bench.optimizer

bench-dynamics: venv
	$(BIN)/python -m bench.dynamics

bench-synthesis: venv
	$(BIN)/python -m bench.synthesis

# Stage 2 alone from a saved stage 1 (STAGE1=file; read when it exists, else solved there).
bench-stage2: venv
	$(BIN)/python -m bench.stage2 $(SPEC) $(if $(STAGE1),--stage1 $(STAGE1))

# The SQP finish from saved stage ends: make bench-sqp STAGE1=s1.pt END=s2.pt
bench-sqp: venv
	$(BIN)/python -m bench.sqp $(STAGE1) $(END) $(SPEC)

bench-synthesis-ipopt: venv
	$(BIN)/python -m bench.ipopt_synthesis

bench-groundtruth: venv
	$(BIN)/python -m bench.groundtruth

# The runs, each from the other runs (CLIPS=... for some of them).
bench-groundtruth-runs: venv
	$(BIN)/python -m bench.groundtruth --behavior run $(CLIPS)

# The cmu-31 jump turns, each from the other three, the root's heading out of the space.
bench-turns: venv
	$(BIN)/python -m bench.groundtruth --turns --heading separate

# Section 5's comparison on 13_11: 6-D with the prior, 20-D with and without, full space.
bench-dimensions: venv
	$(BIN)/python -m bench.groundtruth --dims 6 13_11
	$(BIN)/python -m bench.groundtruth --dims 20 13_11
	$(BIN)/python -m bench.groundtruth --dims 20 --prior 0 13_11
	$(BIN)/python -m bench.groundtruth --dims full --prior 0 13_11

bench-batch: venv
	$(BIN)/python -m bench.batch

bench-phases: venv
	$(BIN)/python -m bench.phases

bench-service: venv
	$(BIN)/python -m bench.service

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
