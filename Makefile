# `make test` and `make demo` are all a user needs on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo install clean gpu-check constraints

# constraints.txt pins every package to the versions the suite last passed with (repeatable
# installs); `pip install .` alone does not read it.
$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip >/dev/null
	$(PY) -m pip install -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

demo: $(STAMP)
	$(VENV)/bin/deviloc-jax demo

# On a machine with an accelerator: the port and the PyTorch original, one JSON (docs/benchmarks.md).
# No install step: the venv (jax with CUDA, torch) and $$DEVILOC_CACHE/wheels come with the machine.
gpu-check:
	$(VENV)/bin/deviloc-jax gpu-check --out $(or $(GPU_CHECK_OUT),gpu_check.json)

# after `make test` passed on upgraded packages: record their versions
constraints: $(STAMP)
	{ sed -n '1,2p' constraints.txt; $(PY) -m pip freeze --exclude-editable | grep -iv '^deviloc'; } > constraints.txt.new
	mv constraints.txt.new constraints.txt

clean:
	rm -rf $(VENV) build *.egg-info
