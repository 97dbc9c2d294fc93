# photon_bake developer and CI entry points (GNU make).
#
# Quick start: `make demo` and `make test` set everything up from nothing.
# Environments (all gitignored, created on demand, refreshed when their
# requirements file changes):
#   .venv                 Python 3.11, bpy 4.5.4 + numpy + embreex + xatlas + pytest
#   .venv-install         Python 3.11, bpy 4.5.4 + pytest only (install-from-zip test)
#   .venv-bpy42[-install] Python 3.11, bpy 4.2.x   (compatibility matrix)
#   .venv-bpy53[-install] Python 3.13, bpy 5.3.1   (compatibility matrix)

SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON311 ?= python3.11
PYTHON313 ?= env PYENV_VERSION=3.13.0 python3.13

VENV_PY := .venv/bin/python
PYTEST_ARGS ?=

# The install-from-zip test runs the built extension under a Python that has
# bpy + pytest but neither embreex nor xatlas, so the bundled wheels are used.
INSTALL_TEST_ENV = PHOTON_BAKE_INSTALL_TEST_PYTHON=$(CURDIR)/$(1)/bin/python

# $(call venv_rule,DIR,PYTHON,REQUIREMENTS): DIR/.stamp is (re)made when the
# requirements file changes. An existing environment is updated in place.
define venv_rule
$(1)/.stamp: $(3)
	@$(2) -c 'import sys' 2>/dev/null || { echo "error: '$(2)' is not available; it is needed for $(1)" >&2; exit 1; }
	test -x $(1)/bin/python || $(2) -m venv $(1)
	$(1)/bin/python -m pip install --upgrade-strategy only-if-needed -r $(3)
	touch $$@
endef

$(eval $(call venv_rule,.venv,$(PYTHON311),requirements.txt))
$(eval $(call venv_rule,.venv-install,$(PYTHON311),requirements-install-test.txt))
$(eval $(call venv_rule,.venv-bpy42,$(PYTHON311),requirements/bpy42.txt))
$(eval $(call venv_rule,.venv-bpy42-install,$(PYTHON311),requirements/bpy42-install-test.txt))
$(eval $(call venv_rule,.venv-bpy53,$(PYTHON313),requirements/bpy53.txt))
$(eval $(call venv_rule,.venv-bpy53-install,$(PYTHON313),requirements/bpy53-install-test.txt))

# Compatibility matrix: NAME:ENV:INSTALL_TEST_ENV. `default` is the .venv suite.
MATRIX ?= default bpy42 bpy53
MATRIX_default := .venv:.venv-install
MATRIX_bpy42 := .venv-bpy42:.venv-bpy42-install
MATRIX_bpy53 := .venv-bpy53:.venv-bpy53-install
MATRIX_ENVS := $(foreach m,$(MATRIX),$(subst :, ,$(MATRIX_$(m))))

.PHONY: help venv venv-install venvs-matrix demo test bench bench-cluster wheels extension \
        test-matrix test-blender clean

help:
	@echo "make demo         bake the demo scene (sets up .venv first)"
	@echo "make test         build the extension and run the pytest suite"
	@echo "make bench        run the engine benchmarks"
	@echo "make bench-cluster the classroom on the local pool against a Dask LocalCluster"
	@echo "make wheels       download the bundled embreex/xatlas wheels into wheels/"
	@echo "make extension    build dist/photon_bake-<version>-<platform>.zip"
	@echo "make test-matrix  run the suite under bpy 4.5 (default), 4.2 and 5.3"
	@echo "make test-blender run the real-Blender test tier"
	@echo "make clean        remove build outputs (keeps venvs and wheels)"

venv: .venv/.stamp
venv-install: .venv-install/.stamp
venvs-matrix: $(addsuffix /.stamp,$(MATRIX_ENVS))

demo: venv
	$(VENV_PY) tools/demo.py

bench: venv
	$(VENV_PY) benchmarks/bench.py

bench-cluster: venv
	$(VENV_PY) benchmarks/cluster.py

wheels: venv
	$(VENV_PY) tools/fetch_wheels.py

extension: wheels
	$(VENV_PY) tools/build_extension.py --output-dir dist

test: extension venv-install
	$(call INSTALL_TEST_ENV,.venv-install) $(VENV_PY) -m pytest -q tests $(PYTEST_ARGS)

test-matrix: extension venvs-matrix
	$(VENV_PY) tools/test_matrix.py $(foreach m,$(MATRIX),$(m):$(MATRIX_$(m))) -- $(PYTEST_ARGS)

test-blender:
	bash tests/real_blender/run.sh

clean:
	rm -rf dist build .pytest_cache
	find . -path ./.venv -prune -o -path './.venv-*' -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +
