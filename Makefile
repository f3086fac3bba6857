# The two set-up commands of README.md: `make demo` (the main job) and `make test`.
# Both create .venv on first use; requirements*.txt pin everything (bpy 5.0.1 needs Python 3.11).
# requirements-farm.txt (Dask, farm tools) is the command line's optional extra; the add-on never needs it.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

# The other supported Blender versions: each has its own venv (.venv-bpy4.2, ...) pinned by
# requirements-bpy<version>.txt, and `make test` runs the compatibility subset (the tests marked
# `compat` in their own files; tests/conftest.py says which) on each after the whole suite on
# 5.0.1.  bpy 5.2 needs Python 3.13: python3.13 if it runs, else the newest 3.13 that pyenv has.
COMPAT_VERSIONS := 4.2 4.5 5.2
PYTHON313 ?= $(shell python3.13 -c 'import sys; print(sys.executable)' 2>/dev/null || \
	PYENV_VERSION=$$(pyenv versions --bare 2>/dev/null | grep -E '^3\.13(\.[0-9]+)?$$' | sort -t. -k3,3n | tail -1) \
	pyenv which python3.13 2>/dev/null)
compat_python = $(if $(filter 5.%,$(1)),$(PYTHON313),$(PYTHON))
compat_pyver  = $(if $(filter 5.%,$(1)),3.13,3.11)
COMPAT_STAMPS := $(foreach v,$(COMPAT_VERSIONS),.venv-bpy$(v)/.installed)

.PHONY: demo test test-main test-versions bench stress clean

$(STAMP): requirements.txt requirements-dev.txt requirements-farm.txt
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "bpy 5.0.1 needs Python 3.11, found " + sys.version' 
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-dev.txt
	$(PY) -m pip install --quiet -r requirements-farm.txt  # optional for users; CI tests the farm backends
	touch $(STAMP)

demo: $(STAMP)
	$(PY) scripts/demo.py --out out/demo

# The main suite, then the subset on every other version; all of them run, and any failure fails.
test: $(STAMP) $(COMPAT_STAMPS)
	@status=0; \
	$(PY) -m pytest -q || status=1; \
	$(MAKE) --no-print-directory test-versions || status=1; \
	exit $$status

test-main: $(STAMP)
	$(PY) -m pytest -q

test-versions: $(COMPAT_STAMPS)
	@status=0; for v in $(COMPAT_VERSIONS); do \
	  echo "== Blender $$v: compatibility subset (pytest -m compat)"; \
	  .venv-bpy$$v/bin/python -m pytest -q -m compat -p no:cacheprovider || status=1; \
	done; exit $$status

.venv-bpy%/.installed: requirements-bpy%.txt
	@test -n "$(call compat_python,$*)" || { echo "make: bpy $* needs Python $(call compat_pyver,$*), and none was found" \
	  "(neither python$(call compat_pyver,$*) on PATH nor in pyenv; install it, or set $(if $(filter 5.%,$*),PYTHON313,PYTHON)=/path/to/python$(call compat_pyver,$*))" >&2; exit 1; }
	@$(call compat_python,$*) -c 'import sys; v = "$(call compat_pyver,$*)"; assert "%d.%d" % sys.version_info[:2] == v, \
	  "bpy $* needs Python " + v + ", found " + sys.version'
	test -x .venv-bpy$*/bin/python || $(call compat_python,$*) -m venv .venv-bpy$*
	.venv-bpy$*/bin/python -m pip install --quiet --upgrade pip
	.venv-bpy$*/bin/python -m pip install --quiet -r requirements-bpy$*.txt
	touch $@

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
	rm -rf $(VENV) $(foreach v,$(COMPAT_VERSIONS),.venv-bpy$(v)) out bench_out .pytest_cache
