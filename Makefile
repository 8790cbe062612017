# Everything a fresh machine needs, from nothing: `make run` (the main job) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install run test test-all clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip setuptools wheel
	$(BIN)/pip install -q -e '.[test,plot,compare,render,track]'
	touch $(STAMP)

install: $(STAMP)

# router + 2 worker processes + learner on this machine, over Zenoh on loopback
run: $(STAMP)
	$(BIN)/pi2 local --task viapoint-10 --workers 2 --updates 100 --rollouts 10 --seed 0 --out runs/viapoint-10

# the layering contracts of pyproject.toml ([tool.importlinter]), then the tests
test: $(STAMP)
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ''

clean:
	rm -rf $(VENV) runs .pytest_cache
