# Two commands set up everything on a fresh machine (Python 3.11, pip, gcc):
#   make demo   the main job
#   make test   the test suite
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
EXTRAS ?= vision,compute,sim,train,record,certs,dev
TORCH  ?= torch==2.13.0

.PHONY: demo test setup bench lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml tools/setup/system_deps.sh
	@bash tools/setup/system_deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, from the CPU wheel, so the train extra's range installs nothing more
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
	@touch $(STAMP)

test: $(STAMP)
	@$(PY) -m pytest -q $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

demo: $(STAMP)
	$(PY) -m tools.demo $(DEMO_ARGS)

bench: $(STAMP)
	$(PY) -m tools.bench.bus

lint: $(STAMP)
	$(PY) -m ruff check shared_schema services tools tests

clean:
	rm -rf $(VENV) .pytest_cache out
