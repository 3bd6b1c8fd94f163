# Quick start: `make run` (paper scenarios, figures, the quickstart sweep) and `make test` (the test suite).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out

.PHONY: run test test-slow lint format clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml $(BIN)/activate
	$(BIN)/pip install --quiet -e '.[test,dist]'
	touch $@

run: $(VENV)/.installed
	$(BIN)/jaxmm simulate --system nhh --scenario paper --t-final 20 --out $(OUT)/paper_nhh --force
	$(BIN)/jaxmm simulate --system nhnh --scenario paper --t-final 20 --out $(OUT)/paper_nhnh --force
	rm -rf $(OUT)/quickstart
	$(BIN)/jaxmm sweep sweeps/quickstart.toml --out $(OUT)/quickstart
	@echo "Figures: $(OUT)/paper_nhh/*.png and $(OUT)/paper_nhnh/*.png"
	@echo "Quickstart sweep report: $(OUT)/quickstart/report/report.html"

test: $(VENV)/.installed
	$(BIN)/ruff check jaxmm tests benchmarks
	$(BIN)/ruff format --check jaxmm tests benchmarks
	$(BIN)/python -m pytest -q

test-slow: $(VENV)/.installed
	$(BIN)/python -m pytest -q -m slow

lint: $(VENV)/.installed
	$(BIN)/ruff check jaxmm tests benchmarks
	$(BIN)/ruff format --check jaxmm tests benchmarks

format: $(VENV)/.installed
	$(BIN)/ruff format jaxmm tests benchmarks
	$(BIN)/ruff check --fix jaxmm tests benchmarks

clean:
	rm -rf $(VENV) $(OUT)
