# Two commands on a fresh machine: `make demo` and `make test`.
# Each bootstraps .venv from the machine's python3 and (re)installs the project only when
# pyproject.toml changed, so both are quick when nothing changed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# mypy cannot follow setuptools' editable import hook, so it reads the packages through a
# tree of symlinks named as they are imported (mocapbench/<folder>).
TYPECHECK_ROOT := $(VENV)/typecheck
PACKAGES := motion scoring adapters protocol daemon config
EXTRAS ?= test,modbus,serial,canopen,postgres

.PHONY: install demo test lint typecheck pytest bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@command -v tshark >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq tshark >/dev/null; } || echo "tshark missing: the capture tests that read files with it are skipped"
	@command -v chromium >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } || echo "chromium missing: the web page's browser tests are skipped (they fail under CI)"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install --quiet --disable-pip-version-check --upgrade pip
	@$(PY) -m pip install --quiet --disable-pip-version-check -e '.[$(EXTRAS)]'
	@rm -rf $(TYPECHECK_ROOT) && mkdir -p $(TYPECHECK_ROOT)/mocapbench
	@for p in $(PACKAGES); do ln -s "$(CURDIR)/$$p" $(TYPECHECK_ROOT)/mocapbench/$$p; done
	@touch $@

demo: $(STAMP)
	$(VENV)/bin/mocapbench demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: $(STAMP)
	cd $(TYPECHECK_ROOT) && $(CURDIR)/$(VENV)/bin/mypy --config-file $(CURDIR)/pyproject.toml \
		--cache-dir $(CURDIR)/.mypy_cache $(addprefix -p mocapbench.,$(PACKAGES))

pytest: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

test: lint typecheck pytest

bench: $(STAMP)
	$(PY) -m benchmarks $(BENCH_ARGS)

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache build *.egg-info
