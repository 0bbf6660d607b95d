# One-command setup: `make demo` and `make test` build .venv themselves on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1
export MPLBACKEND ?= Agg

.PHONY: venv demo test lint evaluate benchmark clean

venv: $(STAMP)

# Reinstall only when the dependency lists or the package metadata change.: Python
# compiles what is imported when it is first imported, not every module of every package at install.
$(STAMP): requirements.txt constraints.txt setup.py setup.cfg package.xml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -c constraints.txt -r requirements.txt
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	# setup.cfg puts the scripts where `ros2 run` looks (lib/tsma_ros); link them onto the venv's PATH too
	for s in tsma tsma_node; do ln -sf ../lib/tsma_ros/$$s $(BIN)/$$s; done
	# numba compiles cold in every process that calls a kernel (100 s of a core): once here, in two
	# parts side by side (tsma_ros/warm.py), into the cache every later process loads
	$(BIN)/python -m tsma_ros.warm kernel & pid=$$!; $(BIN)/python -m tsma_ros.warm level && wait $$pid
	touch $(STAMP)

# colcon in a venv of its own: test/test_colcon.py builds the package as a train's computer does
COLCON_VENV := .venv-colcon
COLCON_STAMP := $(COLCON_VENV)/.installed
$(COLCON_STAMP): requirements-colcon.txt constraints-colcon.txt
	test -x $(COLCON_VENV)/bin/python || $(PY) -m venv $(COLCON_VENV)
	$(COLCON_VENV)/bin/python -m pip install --quiet --disable-pip-version-check -c constraints-colcon.txt -r requirements-colcon.txt
	touch $(COLCON_STAMP)

demo: venv
	$(BIN)/python -m tsma_ros.cli simulate --profile idealised-140m --speed-kmh 120 --noise 0.03 --seed 0 \
		--out demo_out/drive --plot demo_out/drive.png --force
	$(BIN)/python -m tsma_ros.cli replay demo_out/drive --out demo_out/replay --force

lint: venv
	$(BIN)/ruff check tsma_ros test benchmarks

test: venv $(COLCON_STAMP) lint
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup test

evaluate: venv
	$(BIN)/python -m tsma_ros.cli evaluate

benchmark: venv
	$(BIN)/python benchmarks/bench_forward.py
	$(BIN)/python benchmarks/bench_realtime.py
	$(BIN)/python benchmarks/bench_model.py

clean:
	rm -rf $(VENV) $(COLCON_VENV) demo_out .pytest_cache
