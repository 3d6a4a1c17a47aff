# The README's two commands: `make run` (the main job) and `make test` (every test, lint, types).
# Both create or reuse .venv with nothing but python3 >= 3.11 on the machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
OUT ?= runs/quick
PRESET ?= quick

.PHONY: run test lint typecheck pytest bench clean

$(STAMP): pyproject.toml
	$(PY) -c 'import sys; assert sys.version_info >= (3, 11), "coadapt needs Python >= 3.11"'
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/coadapt reproduce --preset $(PRESET) --out $(OUT) --resume

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

typecheck: $(STAMP)
	$(BIN)/mypy

# The Ray tests run in a pytest process of their own, last: a Ray session that goes down can
# take its driver process with it, and must not take the rest of the suite along.
pytest: $(STAMP)
	$(BIN)/python -m pytest -m "not ray"
	$(BIN)/python -m pytest -m ray

test: lint typecheck pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_env.py
	$(BIN)/python benchmarks/bench_trainer.py
	$(BIN)/python benchmarks/profile_episode.py
	$(BIN)/python benchmarks/bench_pipeline.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
