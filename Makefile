# The two set-up commands of README.md: `make demo` (the main job) and `make test`.
# Both create .venv on first use; requirements*.txt pin everything (bpy 5.0.1 needs Python 3.11).
# requirements-farm.txt (Dask, farm tools) is the command line's optional extra; the add-on never needs it.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench stress clean

$(STAMP): requirements.txt requirements-dev.txt requirements-farm.txt
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "bpy 5.0.1 needs Python 3.11, found " + sys.version' 
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-dev.txt
	$(PY) -m pip install --quiet -r requirements-farm.txt  # optional for users; CI tests the farm backends
	touch $(STAMP)

demo: $(STAMP)
	$(PY) scripts/demo.py --out out/demo

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) scripts/bench_patterns.py
	$(PY) scripts/bench_reconstruct.py
	$(PY) scripts/bench_cryptomatte.py
	$(PY) scripts/bench_subpasses.py
	$(PY) scripts/benchmark.py
	$(PY) scripts/bench_farm.py
	$(PY) scripts/bench_denoise.py

stress: $(STAMP)
	$(PY) scripts/stress.py
	$(PY) scripts/stress_render.py

clean:
	rm -rf $(VENV) out bench_out .pytest_cache
