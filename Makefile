# LATMOS — two commands on a fresh machine:
#   make demo   # install into .venv (first time), then run the main job on the embedded default
#   make test   # install into .venv (first time), then run the test suite
PYTHON ?= python3
VENV   ?= .venv
RUN    ?= runs/demo

.PHONY: demo test test-fast setup lint bench clean

$(VENV)/.installed: pyproject.toml requirements/torch.txt requirements/constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q -r requirements/torch.txt
	$(VENV)/bin/pip install -q -c requirements/constraints.txt -e ".[all,dev]"
	touch $@

setup: $(VENV)/.installed

demo: setup
	HF_HUB_OFFLINE=1 $(VENV)/bin/latmos run --out $(RUN)

test: setup
	HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 $(VENV)/bin/python -m pytest -q

test-fast: setup
	HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 $(VENV)/bin/python -m pytest -q -m "not slow"

lint: setup
	$(VENV)/bin/ruff check pipeline feature_extractors tests benchmarks results experiments

bench: setup
	$(VENV)/bin/python benchmarks/bench_pipeline.py

clean:
	rm -rf $(VENV) runs
