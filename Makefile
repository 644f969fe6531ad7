# arcell: the two README commands are `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: venv browser demo test test-fast test-avx2 lint bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

# Debian's chromium for the dashboard's browser test (Playwright drives it through executable_path;
# never `playwright install`). Idempotent; without root or apt it says so and the test skips, except
# under ARCELL_REQUIRE_BROWSER=1 (.ci/run), where a missing browser fails the test.
CHROMIUM ?= chromium
browser:
	@command -v $(CHROMIUM) >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    (apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium) \
	      || echo "make browser: apt-get could not install chromium: the browser test will skip"; \
	  else echo "make browser: no chromium, and not root with apt-get: the browser test will skip"; fi; }

demo: venv
	$(BIN)/arcell up --scenario belt_drive

# pytest exit code 5 means "no tests collected": treat it as a failure to
# run anything, but do not hide real failures (exit 1).
test: venv browser
	$(BIN)/ruff check .
	$(BIN)/python -m pytest $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "pytest collected no tests (exit 5)"; exit 1; fi; exit $$rc

# The suite as an AVX2-only CPU (no AVX-512, no AMX, so fp32) runs it, on any newer x86 CPU:
# numpy's AVX-512 kernels off, torch's ATen kernels at AVX2, oneDNN capped at AVX2 (then
# arcell.learning.infer.native_bf16 is False and training takes the fp32 path).
AVX2_ENV := NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR" ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2
test-avx2: venv
	$(AVX2_ENV) $(MAKE) test

test-fast: venv
	$(BIN)/python -m pytest -m "not slow and not ros" $(PYTEST_ARGS)

lint: venv
	$(BIN)/ruff check .

bench: venv
	$(BIN)/arcell bench all

clean:
	rm -rf $(VENV) build *.egg-info runs
