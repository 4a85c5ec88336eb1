# Two commands on a fresh machine: `make demo` and `make test`.
# Each bootstraps .venv from the machine's python3 with exactly the versions in uv.lock (uv itself
# comes from tools/uv-requirements.txt, pinned by hash), and re-syncs only when pyproject.toml or
# the lock changed, so both are quick when nothing did. `make lock` updates the lock deliberately.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TOOLS := .tools
UV := $(TOOLS)/bin/uv
# uv uses the machine's interpreter and never downloads one; the lock is the only source of versions.
export UV_PYTHON_DOWNLOADS := never
export UV_PROJECT_ENVIRONMENT := $(VENV)
# mypy cannot follow setuptools' editable import hook, so it reads the packages through a
# tree of symlinks named as they are imported (mocapbench/<folder>).
TYPECHECK_ROOT := $(VENV)/typecheck
PACKAGES := motion scoring adapters protocol daemon config
EXTRAS ?= test modbus serial canopen postgres dask
LOCK_MISMATCH := uv.lock does not match pyproject.toml: run 'make lock' and commit uv.lock with the change

.PHONY: install demo test lockcheck lock lock-upgrade lint typecheck pytest bench soak clean

install: $(STAMP)

$(UV): tools/uv-requirements.txt
	@test -x $(TOOLS)/bin/python || $(PYTHON) -m venv $(TOOLS)
	@$(TOOLS)/bin/python -m pip install --quiet --disable-pip-version-check --require-hashes \
		-r tools/uv-requirements.txt
	@touch $@

$(STAMP): pyproject.toml uv.lock $(UV)
	@command -v tshark >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq tshark >/dev/null; } || echo "tshark missing: the capture tests that read files with it are skipped"
	@command -v nft >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nftables >/dev/null; } || echo "nftables missing: the doctor's firewall tests in network namespaces are skipped"
	@docker compose version >/dev/null 2>&1 || command -v docker-compose >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker-compose >/dev/null; } || echo "docker-compose missing: the test that validates docker-compose.yml with it is skipped"
	@command -v chromium >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } || echo "chromium missing: the web page's browser tests are skipped (they fail under CI)"
	@$(UV) lock --check --quiet --python $(PYTHON) || { echo "$(LOCK_MISMATCH)" >&2; exit 1; }
	@$(UV) sync --quiet --locked --python $(PYTHON) $(addprefix --extra ,$(EXTRAS))
	@rm -rf $(TYPECHECK_ROOT) && mkdir -p $(TYPECHECK_ROOT)/mocapbench
	@for p in $(PACKAGES); do ln -s "$(CURDIR)/$$p" $(TYPECHECK_ROOT)/mocapbench/$$p; done
	@touch $@

# Fails, with what to do, when pyproject.toml changed and the lock was not renewed with it.
lockcheck: $(UV)
	@$(UV) lock --check --quiet --python $(PYTHON) || { echo "$(LOCK_MISMATCH)" >&2; exit 1; }

# Renew the lock for what pyproject.toml asks (versions already locked stay where they can).
lock: $(UV)
	$(UV) lock --python $(PYTHON)

# Move every locked dependency and tool to its newest allowed release; run `make test` before committing.
lock-upgrade: $(UV)
	$(UV) lock --upgrade --python $(PYTHON)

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

test: lockcheck lint typecheck pytest

bench: $(STAMP)
	$(PY) -m benchmarks $(BENCH_ARGS)

# Sessions back to back through serve (one per source) for SOAK_MINUTES, with RSS, descriptors
# and threads sampled and plotted, the codecs' fuzz beside them (docs/reliability.md "The soak").
SOAK_MINUTES ?= 120
SOAK_OUT ?= soak-out
soak: $(STAMP)
	SOAK_MINUTES=$(SOAK_MINUTES) $(PY) tests/soak.py --out $(SOAK_OUT) $(SOAK_ARGS)

clean:
	rm -rf $(VENV) $(TOOLS) .mypy_cache .pytest_cache .ruff_cache build *.egg-info
