# Two commands do all set-up on a fresh machine with Python 3.11 and pip:
#   make demo   -- runs the main job on sample_tiles/ (outputs in demo_out/)
#   make test   -- runs the test suite
# QGIS (optional): make qgis-test installs QGIS 3.x from the system's packages (apt, as root) and runs
# the QGIS checks; make qgis-plugin packages the Processing plugin as dist/lrnav_geo_qgis.zip.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# torch's CPU build comes from PyTorch's CPU wheel index; where that index cannot be reached (a machine whose pip
# sees only its configured registries) the plain requirement is installed from pip's own indexes instead.
# TORCH_INDEX= (empty) skips the CPU index.
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
TORCH_REQUIREMENT := torch==2.13.0

.PHONY: demo test venv bench clean qgis-install qgis-test qgis-plugin qgis-figure

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; install Python 3.11 or run 'make PYTHON=python3 ...'"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# the CPU build of torch first: a bare 'torch' on a clean machine pulls a several-GB CUDA build
	@if [ -n "$(TORCH_INDEX)" ] && $(BIN)/python -m pip install -q --retries 1 --timeout 30 \
	    --index-url "$(TORCH_INDEX)" "$(TORCH_REQUIREMENT)"; then echo "torch: $(TORCH_REQUIREMENT) with the CPU index $(TORCH_INDEX)"; \
	else [ -z "$(TORCH_INDEX)" ] || echo "note: $(TORCH_INDEX) cannot be reached or has no $(TORCH_REQUIREMENT);" \
	    "installing $(TORCH_REQUIREMENT) from pip's configured index"; \
	  $(BIN)/python -m pip install -q "$(TORCH_REQUIREMENT)"; fi
	$(BIN)/python -m pip install -q -e '.[test]'
	# compile the router's numba kernels once (cached beside the sources): a first route then compiles nothing
	$(BIN)/python -c "from geonav.core.astar import warm_up; warm_up(resume=True)"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/lrnav-geo demo --out demo_out

test: $(STAMP)
	$(BIN)/python -m pytest -q tests

# QGIS's Python bindings belong to the system Python (/usr/bin/python3), not to the venv
qgis-install:
	@if /usr/bin/python3 -c "import qgis.core" >/dev/null 2>&1; then echo "QGIS is installed"; \
	else command -v apt-get >/dev/null 2>&1 || { echo "error: no apt-get here; install QGIS and its Python bindings (python3-qgis) yourself"; exit 1; }; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq qgis python3-qgis >/dev/null; fi

qgis-test: $(STAMP) qgis-install
	LRNAV_REQUIRE_QGIS=1 $(BIN)/python -m pytest -q tests/test_qgis.py

qgis-plugin:
	python3 qgis_plugin/package.py dist/lrnav_geo_qgis.zip

# the docs' map picture, drawn by QGIS from demo_out/ (run make demo first)
qgis-figure: qgis-install
	@test -f demo_out/cost.tif || { echo "error: demo_out/cost.tif not found; run make demo first"; exit 1; }
	QT_QPA_PLATFORM=offscreen /usr/bin/python3 docs/qgis_figure.py demo_out docs/img/qgis-demo.jpg

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf demo_out .pytest_cache dist
