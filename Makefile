# pdcouple: `make demo` and `make test` install what is missing, then run.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
# libopenblas0-serial: MUMPS (and numpy) link the generic libblas.so.3, which Debian points at the
# reference BLAS unless an optimised one is installed; with OpenBLAS the plate's MUMPS factorisation
# took 0.30 s instead of 1.02 s (3.4 times faster; bench/README.md). The serial build: MPI ranks
# already use every core.
APT_PACKAGES := python3-dolfinx python3-gmsh python3-scipy python3-pytest python3-venv openmpi-bin \
	libopenblas0-serial
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
export OMPI_ALLOW_RUN_AS_ROOT := 1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM := 1
export OMPI_MCA_rmaps_base_oversubscribe := 1
MPIRUN := mpirun
OUT ?= results
PYTEST := $(PY) -m pytest -q -p no:cacheprovider

.PHONY: setup demo test test-serial test-mpi lint bench pictures clean

setup: $(VENV)/.installed

.apt.stamp: Makefile
	@if ! dpkg -s $(APT_PACKAGES) >/dev/null 2>&1; then \
		echo "installing Debian packages: $(APT_PACKAGES)"; \
		$(SUDO) apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $(APT_PACKAGES) >/dev/null; \
	fi
	@touch $@

$(VENV)/.installed: .apt.stamp pyproject.toml
	@test -x $(PY) || /usr/bin/python3 -m venv --system-site-packages $(VENV)
	@/usr/bin/python3 -c "import numpy; print('numpy==' + numpy.__version__)" > $(VENV)/constraints.txt
	@$(PY) -m pip install -q --disable-pip-version-check -c $(VENV)/constraints.txt -e ".[dev]"
	@$(PY) -c "import dolfinx, petsc4py.PETSc, pyvista, matplotlib, pdcouple" \
		|| (echo "set-up check failed" && exit 1)
	@touch $@

# The flagship demo: crack growth in the pre-cracked cantilever, PD only along the crack path.
demo: setup
	$(MPIRUN) -n 2 $(PY) demos/cantilever.py --model coupled --out $(OUT)/cantilever
	@echo "results in $(OUT)/cantilever: summary.json, curve.csv, curve.png, energy.png, damage.png, fields.xdmf"

test: setup test-serial test-mpi

test-serial: setup
	$(PYTEST) tests

# A test that fails on one rank must not leave the other waiting forever.
test-mpi: setup
	timeout 1800 $(MPIRUN) -n 2 $(PYTEST) tests
	timeout 1800 $(MPIRUN) -n 3 $(PYTEST) -m mpi tests

lint: setup
	$(PY) -m ruff check pdcouple demos tests bench meshes docs
	$(PY) -m ruff format --check pdcouple demos tests bench meshes docs

bench: setup
	$(PY) bench/run.py

# The README's pictures (docs/img): every demo they show, then docs/pictures.py (about 10 min).
pictures: demo
	$(MPIRUN) -n 2 $(PY) demos/cantilever.py --model pd --quiet --out $(OUT)/cantilever_pd
	$(MPIRUN) -n 2 $(PY) demos/equilibrium.py --out $(OUT)/equilibrium
	$(MPIRUN) -n 2 $(PY) demos/lpanel.py --model coupled --quiet --out $(OUT)/lpanel
	$(MPIRUN) -n 2 $(PY) demos/lpanel.py --model coupled --dx 10e-3 --m 7 --patch 5e-3 --quiet --out $(OUT)/lpanel_m7
	$(MPIRUN) -n 2 $(PY) demos/lpanel_adaptive.py --reference $(OUT)/lpanel --quiet --out $(OUT)/lpanel_adaptive
	$(MPIRUN) -n 2 $(PY) demos/three_point_bending.py --model coupled --quiet --out $(OUT)/3pb
	$(MPIRUN) -n 2 $(PY) demos/three_point_bending.py --model pd --quiet --out $(OUT)/3pb_pd
	$(MPIRUN) -n 2 $(PY) demos/griffith.py --quiet --out $(OUT)/griffith
	$(MPIRUN) -n 2 $(PY) demos/griffith.py --m 3 --quiet --out $(OUT)/griffith_m3
	$(PY) docs/pictures.py --results $(OUT)

clean:
	rm -rf $(OUT) .pytest_cache
