# Two commands for a new user: `make reconstruct` and `make test`. Both create .venv on first use.
PYTHON3 ?= python3
VENV    := .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
VIEWER  := $(VENV)/pipeline-viewer/viewer.js

PHOTOS ?=
OUT    ?=
PRESET ?= balanced
POSES  ?=

.PHONY: reconstruct test test-all venv clean-runs bench bench-quick bench-peer bench-suite bench-scale

$(STAMP): requirements.txt pyproject.toml scripts/system-deps.sh $(wildcard stages/nerf/kernels/*.cpp stages/nerf/kernels/*.h)
	bash scripts/system-deps.sh
	test -x $(PY) || $(PYTHON3) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps -e .
	$(PY) -c "import open3d, pymeshlab, pycolmap, cv2, torch; print('environment ready: torch', torch.__version__)"
	$(PY) -m stages.nerf.kernels || echo "grid kernels not built: the pure-torch path runs instead (about 5x slower)"
	touch $(STAMP)

# the report's 3-D view (three.js from npm, bundled once); without it the report says why and keeps its pictures
$(VIEWER): pipeline/viewer/viewer.js pipeline/viewer/package.json pipeline/viewer/package-lock.json scripts/build-viewer.sh | $(STAMP)
	bash scripts/build-viewer.sh $(VIEWER) || echo "report 3-D view not built: the report shows still pictures of the mesh"

venv: $(STAMP) $(VIEWER)

reconstruct: $(STAMP) $(VIEWER)
	$(PY) -m pipeline reconstruct $(PHOTOS) --preset $(PRESET) $(if $(OUT),--out $(OUT)) $(if $(POSES),--poses $(POSES))

test: $(STAMP) $(VIEWER)
	$(PY) -m pytest -m "not slow"

test-all: $(STAMP) $(VIEWER)
	$(PY) -m pytest

clean-runs:
	rm -rf runs

# Speed against error, ours beside the baselines, on this machine; regenerates BENCHMARKS.md and bench/plots/.
# The nerfstudio peer gets its own venv (bench/.venv-ns), never the project's dependencies; when it cannot
# be installed the other methods still run and BENCHMARKS.md says why.
bench/.venv-ns/.installed: bench/setup_nerfstudio.sh bench/ns_sitecustomize.py
	bash bench/setup_nerfstudio.sh || echo "nerfstudio baseline unavailable: see BENCHMARKS.md"

bench-peer: bench/.venv-ns/.installed

bench: $(STAMP) bench-peer
	$(PY) -m bench.run --list standard --fresh

# The Robovision suite's rows of the standard list alone (kept beside the other scenes' rows).
bench-suite: $(STAMP)
	$(PY) -m bench.run --list standard --only robovision-suite

# How each stage's time and memory grow with the number of photos (synthetic, 25-200 views), with and
# without depth.view_selection; bench/scale.json, the table in BENCHMARKS.md, bench/plots/scale.png.
bench-scale: $(STAMP)
	$(PY) -m bench.scale
	$(PY) -m bench.run --report-only

bench-quick: $(STAMP)
	$(PY) -m bench.run --list quick --fresh
