# rowpilot: `make demo` and `make test` work on a fresh clone (Python >= 3.11).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check -q

.PHONY: demo test lint typecheck unit bench mutation system-deps clean replay-fixture opencv-samples

$(VENV)/.runtime: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -e .
	touch $@

$(VENV)/.test: pyproject.toml $(VENV)/.runtime
	$(PIP) install -e '.[test,cluster]'
	touch $@

## demo: closed-loop run on the simulated field (the embedded default)
demo: $(VENV)/.runtime
	mkdir -p out
	$(VENV)/bin/rowpilot sim --scenario config/scenarios/path-c.yaml --png out/demo-path-c.png

## system-deps: socat (slcan across processes), systemd-analyze and chromium (browser
## tests, headless), from apt when missing
system-deps:
	@missing=""; \
	command -v socat >/dev/null || missing="$$missing socat"; \
	command -v systemd-analyze >/dev/null || missing="$$missing systemd"; \
	command -v chromium >/dev/null || missing="$$missing chromium"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  echo "installing:$$missing"; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

## opencv-samples: OpenCV's real chessboard photographs (Debian's opencv-doc) for the
## measure-track test, unpacked into .cache/ (the test skips without them)
SAMPLES := .cache/opencv-samples/usr/share/doc/opencv-doc/examples/data
opencv-samples:
	@if [ ! -f $(SAMPLES)/left01.jpg ]; then \
	  mkdir -p .cache/opencv-samples/deb && cd .cache/opencv-samples/deb && \
	  (apt-get download opencv-doc >/dev/null 2>&1 || \
	   (apt-get update -qq >/dev/null 2>&1 && apt-get download opencv-doc >/dev/null 2>&1)) && \
	  dpkg-deb --fsys-tarfile opencv-doc_*.deb | tar -x -C .. --wildcards \
	    './usr/share/doc/opencv-doc/examples/data/left*.jpg' './usr/share/doc/opencv-doc/copyright' && \
	  rm -f opencv-doc_*.deb || echo "opencv-doc not available: the real-photograph test will skip"; \
	fi

lint: $(VENV)/.test
	$(VENV)/bin/ruff check drivers pipeline firmware_bridge hil_tests bench

typecheck: $(VENV)/.test
	$(VENV)/bin/mypy drivers pipeline firmware_bridge

unit: $(VENV)/.test system-deps opencv-samples
	$(VENV)/bin/pytest -q

## test: lint, type-check (strict on pipeline/ and drivers/) and the whole suite
test: lint typecheck unit

## replay-fixture: regenerate the committed recording the replay test checks bit for bit
replay-fixture: $(VENV)/.runtime
	$(VENV)/bin/rowpilot sim --scenario config/scenarios/replay-fixture.yaml --kernels numpy \
	  --record hil_tests/data/replay-fused.mcap
	$(VENV)/bin/rowpilot replay hil_tests/data/replay-fused.mcap --check

## mutation: mutation testing of the safety-critical modules (bench/mutation.toml); a
## table of killed and surviving mutants and every survivor with file and line. Bench
## time (about 30 min on 2 cores), not CI's: CI runs the fixed sample
## (hil_tests/test_mutation_sample.py).
mutation: $(VENV)/.test
	$(PY) bench/mutation.py

## bench: the timed figures (loop jitter, perception against its baseline, daemon/VCU loss,
## the shutdown budget, the simulator's speed against the previous renderer)
bench: $(VENV)/.test system-deps
	$(PY) bench/loop.py
	$(PY) bench/perception.py
	$(PY) bench/rowlock.py
	$(PY) bench/daemon_loss.py --runs 5
	$(PY) bench/shutdown.py --runs 5
	NUMBA_NUM_THREADS=1 taskset -c 0 $(PY) bench/sim_speed.py --runs 3

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
