# Everything a fresh machine needs: `make test` and `make demo` create .venv themselves, from the locks.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SHARED ?= ../shared
# The locks pin every package (locks/compile.py says how they are made); pip itself is pinned here.
LOCK := locks/dev.txt
RUNTIME_LOCK := locks/runtime.txt
COMPAT_LOCK := locks/compat.txt
PIP_VERSION := 26.3.1

.PHONY: setup test test-matrix demo bench lint lock clean

setup: $(STAMP)

# torch comes first, alone: torch==2.13.0 is the CPU build on the build machines' disk, and resolving it
# together with the rest could pick a CUDA build. The project itself goes in last, without dependencies,
# so nothing but the lock decides what is installed.
$(STAMP): $(LOCK) $(RUNTIME_LOCK) $(COMPAT_LOCK) pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "pip==$(PIP_VERSION)"
	$(PY) -m pip install "$$(grep -m1 '^torch==' $(LOCK))"
	$(PY) -m pip install -r $(LOCK)
	$(PY) -m pip install --no-deps --no-build-isolation -e .
	$(PY) -m pip install --quiet --no-deps --upgrade --target $(VENV)/compat/duckdb1 -r $(COMPAT_LOCK)
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile tests

# The suite under the BLAS kernels and CPU counts machines differ in (long: three full runs; not part of CI).
test-matrix: $(STAMP)
	env -u OPENBLAS_CORETYPE $(MAKE) test
	OPENBLAS_CORETYPE=Haswell $(MAKE) test
	taskset -c 0 $(MAKE) test

demo: $(STAMP)
	$(PY) examples/demo.py --shared $(SHARED) --out build/demo

bench: $(STAMP)
	$(PY) bench/run_all.py $(if $(QUICK),--quick,)

lint: $(STAMP)
	$(VENV)/bin/ruff check mapbuild runtime tests bench examples
	$(VENV)/bin/mypy mapbuild runtime

# Re-resolve both locks from the indexes, in a throw-away venv (then `make setup` installs the new pins).
lock:
	rm -rf build/lockenv
	$(PYTHON) -m venv build/lockenv
	build/lockenv/bin/python -m pip install --quiet "pip==$(PIP_VERSION)"
	build/lockenv/bin/python locks/compile.py
	rm -rf build/lockenv

clean:
	rm -rf $(VENV) build .pytest_cache .mypy_cache
