PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test test-all lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e .
	touch $@

$(VENV)/.installed-dev: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/physcap demo --out runs/demo

test: $(VENV)/.installed-dev
	$(BIN)/ruff check physcap_jax tests scripts
	$(BIN)/pytest

test-all: $(VENV)/.installed-dev
	PHYSCAP_TEST_XLA_OPT=default $(BIN)/pytest -m ''

bench: $(VENV)/.installed-dev
	$(BIN)/physcap bench sim

clean:
	rm -rf $(VENV) runs
