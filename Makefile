# One command sets everything up and runs the job: `make demo`, `make test` (the suite CI runs),
# `make test-fast` (the development loop: the suite without the tests marked slow).
# The venv is built once; pyproject.toml changes re-install the project.
VENV ?= .venv
PY := $(VENV)/bin/python
# torch is installed first, pinned, so pip never pulls a multi-GB CUDA build. On a machine with
# internet access and no local wheel, point TORCH_INDEX at PyTorch's CPU wheel index.
TORCH_VERSION ?= 2.13.0
TORCH_INDEX ?=
PYTEST_ARGS ?=
# pytest-xdist workers (auto: one per CPU) and their scheduling: tests marked xdist_group("ray")
# share one worker (one local Ray), the others are spread test by test
PYTEST_WORKERS ?= auto
XDIST = -n $(PYTEST_WORKERS) --dist loadgroup

.PHONY: setup demo test test-fast lint clean-venv

setup: $(VENV)/.installed

# The editable build's one output is setuptools' "Editable installation" notice (an InformationOnly
# warning about this package-dir mapping, not a problem): that message alone is ignored.
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==$(TORCH_VERSION) $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	PYTHONWARNINGS='ignore:Editable installation' $(PY) -m pip install --quiet -e '.[dev]'
	touch $@

demo: setup
	$(VENV)/bin/mpc-clone demo

test: setup
	$(PY) -m pytest -q $(XDIST) $(PYTEST_ARGS)

test-fast: setup
	$(PY) -m pytest -q $(XDIST) -m "not slow" $(PYTEST_ARGS)

lint: setup
	$(VENV)/bin/ruff check src datamodules lightning_modules callbacks tests

clean-venv:
	rm -rf $(VENV)
