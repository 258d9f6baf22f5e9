# Two entry points: `make demo` (the main job on the emulated stage) and `make test`.
# Both create the virtual environment inside the checkout on first use.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test experiment bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/nctf demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/nctf bench laws

clean:
	rm -rf $(VENV) build *.egg-info

experiment: $(STAMP)
	$(BIN)/nctf experiment --out results
