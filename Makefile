PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test test-all lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# editable_mode=compat: the classic editable install (the source tree on sys.path), which
# setuptools installs without its "editable installation" warning
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e . --config-settings editable_mode=compat
	touch $@

$(VENV)/.installed-dev: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e '.[dev]' --config-settings editable_mode=compat
	touch $@

demo: $(VENV)/.installed
	$(BIN)/physcap demo --out runs/demo

test: $(VENV)/.installed-dev
	$(BIN)/ruff check physcap_jax tests scripts
	$(BIN)/pytest

test-all: $(VENV)/.installed-dev
	$(BIN)/pytest -m ''

bench: $(VENV)/.installed-dev
	$(BIN)/physcap bench sim

clean:
	rm -rf $(VENV) runs
