# Two commands for a new user: `make demo` (localize the embedded scene) and `make test` (the suite without the
# tests marked slow: minutes). `make test-full` runs every test, slow ones included (CI runs it: .ci/run).
# Both create .venv and install the project into it when missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH ?= torch==2.13.0

.PHONY: demo test test-full install clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet -e ".[test,notebooks,ray,report]"
	touch $@

install: $(VENV)/.installed

demo: $(VENV)/.installed
	$(PY) -m loc_pipeline.localize --dataset synthetic

test: $(VENV)/.installed
	$(PY) -m pytest -q -m "not slow" --durations=15

test-full: $(VENV)/.installed
	$(PY) -m pytest -q --durations=15

clean:
	rm -rf outputs datasets/synthetic
