# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Both install exactly the versions in the committed uv.lock (`uv sync --locked` fails when
# pyproject.toml and the lock disagree, instead of resolving anew).
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
# uv itself, pinned, in a small venv of its own (`uv sync` keeps .venv exactly at the lock, so
# it would remove a uv installed inside it).
UV_VERSION ?= 0.13.15
TOOLS ?= .tools
UV := $(TOOLS)/bin/uv
# Compiled bytecode keeps imports at ~3 s instead of ~8 s when PYTHONDONTWRITEBYTECODE is set.
export UV_COMPILE_BYTECODE := 1
export UV_PROJECT_ENVIRONMENT := $(abspath $(VENV))

# Mitsuba's LLVM variants (llvm_ad_mono) need LLVM 19: Debian's libllvm19. `make test` installs
# it when it is missing (apt-get as root, else via sudo) and points Dr.Jit at it.
LIBLLVM19 ?= /usr/lib/x86_64-linux-gnu/libLLVM.so.19.1

.PHONY: venv demo test test-fast test-portable lint docs clean libllvm19 lock upgrade-check

$(UV):
	$(PYTHON) -m venv $(TOOLS)
	$(TOOLS)/bin/python -m pip install -q --disable-pip-version-check "uv==$(UV_VERSION)"

$(VENV)/.stamp: pyproject.toml uv.lock $(UV)
	$(UV) sync --locked --all-extras --python $(PYTHON)
	touch $@

venv: $(VENV)/.stamp

# Maintainers: re-resolve the lock after changing a dependency in pyproject.toml (commit both).
lock: $(UV)
	$(UV) lock

# Maintainers: the newest versions pyproject.toml allows, in a throw-away venv, tested; the lock
# is not touched. Not part of CI.
upgrade-check: venv libllvm19
	DRJIT_LIBLLVM_PATH=$(LIBLLVM19) $(PYTHON) tools/upgrade_check.py --uv $(UV) --python $(PYTHON) \
		--locked-python $(PY)

# The main job: the sweep of the angular rate on the paper's scene and the embedded catalogue.
demo: venv
	$(VENV)/bin/starbench catalog query --ra 150 --dec 15 --fov-deg 16 --mag-limit 6.95
	$(VENV)/bin/starbench eval run --sweep omega=0..10 --out out/demo

libllvm19:
	@if [ -e "$(LIBLLVM19)" ]; then exit 0; fi; \
	if ! command -v apt-get >/dev/null 2>&1; then \
		echo "libllvm19: no apt-get here; Mitsuba falls back to its scalar variant" >&2; exit 0; fi; \
	if [ "$$(id -u)" = 0 ]; then SUDO=; \
	elif command -v sudo >/dev/null 2>&1; then SUDO="sudo -n"; \
	else echo "libllvm19: not root and no sudo; cannot install it" >&2; exit 0; fi; \
	echo "installing libllvm19 (apt-get) for Mitsuba's LLVM variant" >&2; \
	{ $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq \
		--no-install-recommends libllvm19 >/dev/null; } || \
	echo "libllvm19: apt-get failed; Mitsuba falls back to its scalar variant" >&2

# The whole suite on every core (pytest-xdist; a file's tests stay in one worker, so module
# fixtures are built once), the 25 slowest tests listed. CI runs it, then test-portable.
PYTEST_PAR := -n auto --dist loadfile
test: venv libllvm19
	DRJIT_LIBLLVM_PATH=$(LIBLLVM19) $(PY) -m pytest -q $(PYTEST_PAR) --durations=25

# Local work: the suite without the tests marked slow (whole sweeps, datasets, subprocess
# fan-outs); `make test` still runs them.
test-fast: venv libllvm19
	DRJIT_LIBLLVM_PATH=$(LIBLLVM19) $(PY) -m pytest -q $(PYTEST_PAR) -m "not slow"

# The numerics-sensitive tests again on another CPU code path than the host's: numpy's
# dispatched SIMD kernels switched off down to its baseline, numba compiling for a generic
# x86-64. Tolerances, not the host's rounding, must make them pass.
PORTABLE_ENV := NPY_DISABLE_CPU_FEATURES="X86_V3 X86_V4 AVX512_ICL AVX512_SPR" \
	NUMBA_CPU_NAME=generic
PORTABLE_TESTS := tests/test_fixed_reference.py tests/test_render.py tests/test_noise.py \
	tests/test_detect.py tests/test_denoise.py tests/test_restore.py tests/test_process.py \
	tests/test_attitude.py tests/test_score.py tests/test_trail_detect.py tests/test_table3.py \
	tests/test_quickdetect.py tests/test_trail_fit.py tests/test_psf_fit.py tests/test_lens_distortion.py \
	tests/test_local_psf_kernel.py tests/test_hot_pixels_ideal.py tests/test_identify_ellipses.py \
	tests/test_recover.py
test-portable: venv libllvm19
	$(PORTABLE_ENV) DRJIT_LIBLLVM_PATH=$(LIBLLVM19) $(PY) -m pytest -q $(PYTEST_PAR) \
		-p no:cacheprovider $(PORTABLE_TESTS)

lint: venv
	$(VENV)/bin/ruff check .

# The site (mkdocs.yml, docs/, API pages from the docstrings) into site/; any warning fails.
docs: venv
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

clean:
	rm -rf $(VENV) $(TOOLS) build site *.egg-info
