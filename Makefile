# mfp developer commands. `make install` creates .venv with the CPU build of torch.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch is installed first and pinned, so nothing later pulls a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0

.PHONY: install train test test-full bench lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

install: $(BIN)/python
	$(BIN)/pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/pip install --quiet -e ".[dev,export]"
	$(BIN)/python -c "import torch; assert not torch.version.cuda, 'a CUDA build of torch was installed'; print('torch', torch.__version__, 'CPU build')"

train: install
	$(BIN)/python -m mfp.run $(ARGS)

# one pytest worker per core (pytest-xdist); a file's tests stay on one worker, sharing its fixtures
TEST_WORKERS ?= 2
test: install
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile $(ARGS)

test-full: install
	$(BIN)/python -m pytest -q -m "slow or not slow" $(ARGS)

bench: install
	$(BIN)/python benchmarks/generator.py
	$(BIN)/python benchmarks/loader.py

lint: install
	$(BIN)/ruff check mfp tests benchmarks experiments
	$(BIN)/lint-imports

clean:
	rm -rf data/cache logs outputs multirun .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
