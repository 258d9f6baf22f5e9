# Two entry points: `make demo` (the main job on the emulated stage) and `make test`.
# Both create the virtual environment inside the checkout on first use.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# The environment is exactly requirements.lock (every package pinned, with hashes);
# the project itself is installed on top without resolving anything again.
# `make lock` regenerates the lock from pyproject.toml's ranges (needs network).
LOCK_CMD := uv pip compile pyproject.toml build-requirements.in --extra dev --extra report \
	--python-version 3.11 --python-platform x86_64-manylinux_2_28 \
	--generate-hashes --no-header -o requirements.lock

.PHONY: demo test experiment bench clean lock

$(STAMP): pyproject.toml requirements.lock
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --require-hashes --no-deps -r requirements.lock
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python -m pip check
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/nctf demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/nctf bench laws

lock:
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/python -m pip install --quiet uv
	.venv-lock/bin/$(LOCK_CMD)
	rm -rf .venv-lock

clean:
	rm -rf $(VENV) build *.egg-info

experiment: $(STAMP)
	$(BIN)/nctf experiment --out results
