# Two commands for a newcomer: `make run` and `make test`. Both set up first (idempotent).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.scanfuse-installed
OUT    ?= out

.PHONY: setup setup-test run test reliability lint typecheck unit figures bench clean

setup: $(STAMP)
	@scripts/ensure-system-deps.sh
	@$(BIN)/python -m service.web.vendor
	@$(BIN)/python -m service.warmup

# make test also needs a browser for the live page's tests
setup-test: setup
	@scripts/ensure-system-deps.sh --browser

# Re-install only when the dependency list changes.
$(STAMP): pyproject.toml
	@PYTHON=$(PYTHON) scripts/ensure-system-deps.sh
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

## the main job on the embedded default (no hardware): fuse the shipped real recording, write the paper's figures,
## then serve a live session replaying that recording: the page at http://127.0.0.1:8000/ (Ctrl-C stops it)
run: setup
	$(BIN)/scanfuse replay --out $(OUT)/replay
	$(BIN)/scanfuse figures --out $(OUT)/figures
	@echo "scanfuse serve: http://127.0.0.1:8000/ (the live page), /docs (the API); Ctrl-C to stop"
	$(BIN)/scanfuse serve

## lint, type-check, then the whole suite; pytest's "no tests collected" (exit 5) is a failure
test: setup-test lint typecheck unit

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	bash scripts/lint-docker.sh

typecheck: setup
	$(BIN)/mypy

unit: setup-test
	@$(BIN)/python -m pytest; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi; exit $$rc

## the reliability suite at full size (load for 5 minutes, 20+ kill -9 trials, 100+ damaged recordings, fuzzing
## for minutes); it rewrites docs/RELIABILITY.md. `make test` runs it reduced (out/reliability/RELIABILITY.md).
reliability: setup-test
	@SCANFUSE_RELIABILITY=full $(BIN)/python -m pytest tests/reliability -o timeout=3600; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi; exit $$rc

bench: setup
	$(BIN)/python benchmarks/bench_core.py
	$(BIN)/python benchmarks/bench_ingest.py
	$(BIN)/python benchmarks/bench_fusion.py
	$(BIN)/python benchmarks/bench_ply.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .mypy_cache .ruff_cache
