# torch_imgeom: `make demo`, `make test`, `make bench`. Each sets up .venv first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build.
TORCH_SPEC := torch==2.13.0

.PHONY: venv ext demo test bench bench-transforms lint typecheck cxx-warnings clean ceres lane-ab

# The C++ extension torch_imgeom._C is built by the editable install (setup.py). Built
# with --no-build-isolation against the torch above, never a freshly resolved one.
EXT_SOURCES := $(wildcard csrc/*.cpp csrc/*.h)

$(VENV)/.installed: setup.py pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet $(TORCH_SPEC)
	$(PIP) install --quiet setuptools wheel ninja
	TORCH_IMGEOM_FORCE_EXT= TORCH_IMGEOM_NO_EXT=1 $(PIP) install --quiet --no-build-isolation -e '.[test]'
	touch $@

venv: $(VENV)/.ext-built

# Build the extension once, and again when its sources change; with TORCH_IMGEOM_FORCE_EXT=1
# a failed build fails here, and the import check of `ext` fails when the library does not load.
# With -Werror (TORCH_IMGEOM_WERROR): csrc/ compiles without a warning under -Wall -Wextra, torch's
# headers as system headers (setup.py); the stamp is only touched by a build that passed it.
$(VENV)/.ext-built: $(VENV)/.installed $(EXT_SOURCES)
	TORCH_IMGEOM_WERROR=1 $(PIP) install --quiet --no-build-isolation --no-deps -e .
	touch $@

ext: venv
	$(PY) -c "import torch_imgeom as t; assert t.has_cpp_extension(), t.cpp_extension_error(); print('torch_imgeom._C loaded')"

demo: venv
	@echo '--- [1/6] every op and Jacobian checked against autograd, finite differences, compositions (torch_imgeom.verify) ---'
	$(PY) -m torch_imgeom.verify
	@echo '--- [2/6] synthetic pose refinement: 10,000 cameras x 100 points (examples/pose_refinement.py) ---'
	$(PY) -u examples/pose_refinement.py
	@echo '--- [3/6] BAL Ladybug poses-only refinement vs Ceres (examples/bal_pose_refinement.py) ---'
	$(PY) -u examples/bal_pose_refinement.py
	@echo '--- [4/6] BAL Ladybug full bundle adjustment, Ceres'"'"'s algorithm (examples/bal_bundle_adjustment.py) ---'
	@echo '    Ceres 2.2 DENSE_SCHUR: initial 8.509124607e+05, final 1.334431840e+04 in 32 iterations'
	$(PY) -u examples/bal_bundle_adjustment.py --plot bal_bundle_adjustment.png
	@echo '--- [5/6] a network trained end to end through refine_pose: exact vs Gauss-Newton vs no gradient (examples/learn_through_refinement.py) ---'
	$(PY) -u examples/learn_through_refinement.py --plot learn_through_refinement.png
	@echo '--- [6/6] a COLMAP reconstruction (2 cameras, 20 images) adjusted as pycolmap does (examples/colmap_bundle_adjustment.py) ---'
	@echo '    pycolmap 4.2.1: initial cost 8.132228049e+05, final 1.976919406e+03 in 6 iterations'
	$(PY) -u examples/colmap_bundle_adjustment.py --plot colmap_bundle_adjustment.png

# CI and `make test` always build and test the C++ path (both backends run in pytest).
test: export TORCH_IMGEOM_FORCE_EXT = 1
test: ext lint typecheck cxx-warnings
	$(PY) -m pytest -n 2

# csrc/ itself is checked by the extension's build (-Werror above, under venv). benchmarks/ops/layout_floor.cc,
# which includes csrc's headers without torch, compiles without a warning in both its modes (make lane-ab's
# too), two at a time (xargs fails when either does); -Wno-psabi as in setup.py.
cxx-warnings: venv
	printf '%s\n' -UIMGEOM_OLD_LANE_LOOPS '-DIMGEOM_OLD_LANE_LOOPS="../../csrc/imgeom_lane_loops.h"' | xargs -d '\n' -P 2 -I{} \
		g++ -std=c++17 -fsyntax-only -Wall -Wextra -Werror -Wno-psabi {} benchmarks/ops/layout_floor.cc

typecheck: venv
	$(VENV)/bin/mypy torch_imgeom

# `make bench`, a folder per subject under benchmarks/ (README.md there), each script's results beside it:
# ops/bench_ops.py (every op: C++ vs torch path vs kornia vs torch.compile vs vmap(jacrev)), which runs
# refine/bench_refine.py (batched refinement); ops/profile_floors.py (each kernel's floor: lanes vs one
# element at a time, in L2 vs the traffic bound); ops/layout_floor.cc (rows vs structure-of-arrays planes);
# ba/bench_ba.py (bundle adjustment vs native Ceres, built by `ceres`, peers in peers/, growth to 500k
# points); refine/bench_solver_gradients.py (gradients through refine_pose: our backward modes vs
# theseus's); colmap/bench_colmap.py (COLMAP's cameras and bundle adjustment vs pycolmap and kornia).
# By default every script's --quick run (N <= 1e4, B = 100, the shipped BA problems, two camera models
# for the floors, 40 and 100 images), into build/bench/<subject>/; `make bench FULL=1` runs them whole
# (the growth, the peers, N = 1e6: over 45 minutes) and writes the committed results in benchmarks/.
ifeq ($(FULL),1)
BENCH_OUT := benchmarks
BENCH_QUICK :=
else
BENCH_OUT := build/bench
BENCH_QUICK := --quick
endif
# roma and pypose (peers of the rotation ops in benchmarks/ops/bench_ops.py) go in with --no-deps: both
# declare torch, and pypose declares pytest and imports packaging (undeclared); those two come with
# the test extra above (pytest requires packaging), roma imports torch only.
# theseus (a peer in benchmarks/peers/peers_ba.py and bench_refine.py) goes in with --no-deps, or pip would replace torch;
# its CHOLMOD solver is scikit-sparse 0.4 (0.5 dropped what theseus imports), built against
# libsuitesparse-dev, which `ceres` installs. If it fails to build, the benchmark reports theseus
# unavailable and goes on.
$(VENV)/.bench-installed: $(VENV)/.installed | ceres
	$(PIP) install --quiet matplotlib scipy pycolmap==4.2.1
	$(PIP) install --quiet --no-deps roma==1.8.0 pypose==0.9.5
	$(PIP) install --quiet Cython==3.3.2 urdf-parser-py==0.0.4 PyYAML lxml && \
		$(PIP) install --quiet --no-deps --no-build-isolation scikit-sparse==0.4.16 theseus-ai==0.2.3 \
			torchlie==0.1.0 torchkin==0.1.1 || echo "theseus not installed: benchmarks/peers/peers_ba.py reports it unavailable"
	touch $@

bench: export TORCH_IMGEOM_FORCE_EXT = 1
bench: ext $(VENV)/.bench-installed ceres
	$(PY) benchmarks/ops/bench_ops.py $(BENCH_QUICK) --output-dir $(BENCH_OUT)/ops --refine-dir $(BENCH_OUT)/refine
	$(PY) benchmarks/ops/profile_floors.py $(BENCH_QUICK) --output $(BENCH_OUT)/ops/results_floors.md
	$(MAKE) benchmarks/ops/layout_floor
	benchmarks/ops/layout_floor > $(BENCH_OUT)/ops/results_layout.md
	$(PY) benchmarks/ba/bench_ba.py $(BENCH_QUICK) --out $(BENCH_OUT)/ba/results_ba.md --json $(BENCH_OUT)/ba/results_ba.json
	$(PY) benchmarks/refine/bench_solver_gradients.py $(BENCH_QUICK) --out $(BENCH_OUT)/refine/results_solver_gradients.md
	$(PY) benchmarks/colmap/bench_colmap.py $(BENCH_QUICK) --out $(BENCH_OUT)/colmap/results_colmap.md
	@echo "make bench: results in $(BENCH_OUT)/"

# Every torch.func composition of every op on both backends, timed against the explicit Jacobians
# (11 min here, so not part of `make bench`): benchmarks/ops/results_transforms.md.
bench-transforms: export TORCH_IMGEOM_FORCE_EXT = 1
bench-transforms: ext
	$(PY) benchmarks/ops/bench_transforms.py

# The lane loops on rows against the same math on structure-of-arrays planes (benchmarks/ops/layout_floor.cc):
# csrc's headers without torch's, linked to libtorch_cpu for SLEEF (--no-as-needed: only weak references).
TORCH_LIB = $$($(PY) -c "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'lib'))")
LAYOUT_FLOOR_FLAGS = -std=c++17 -O3 -fno-math-errno -ffp-contract=off -Wall -Wextra -Werror -Wno-psabi
LAYOUT_FLOOR_LIBS = -Wl,--no-as-needed -L$(TORCH_LIB) -ltorch_cpu -Wl,-rpath,$(TORCH_LIB)
benchmarks/ops/layout_floor: benchmarks/ops/layout_floor.cc $(EXT_SOURCES) | venv
	$(CXX) $(LAYOUT_FLOOR_FLAGS) -o $@ $< $(LAYOUT_FLOOR_LIBS)

# `make lane-ab OLD=<git revision>`: that revision's csrc/imgeom_lane_loops.h against this checkout's, in
# one process (benchmarks/ops/layout_floor.cc's last table).
OLD ?= HEAD
lane-ab: venv
	mkdir -p build
	git show $(OLD):csrc/imgeom_lane_loops.h > build/lane_loops_old.h
	$(CXX) $(LAYOUT_FLOOR_FLAGS) -DIMGEOM_OLD_LANE_LOOPS='"$(CURDIR)/build/lane_loops_old.h"' -o build/lane_ab \
		benchmarks/ops/layout_floor.cc $(LAYOUT_FLOOR_LIBS)
	build/lane_ab

# Native Ceres Solver baseline for BAL bundle adjustment (benchmarks/ba/ceres_bal.cc;
# results in benchmarks/ba/ceres_reference.md). Debian's libceres-dev (Ceres 2.1) ships no
# pkg-config file, only a CMake config; linking -lceres is enough (libceres.so carries its
# own dependencies), -lglog since the driver calls glog. Eigen's headers are in /usr/include/eigen3.
CERES_CXXFLAGS := -std=c++17 -O3 -DNDEBUG -I/usr/include/eigen3
CERES_LDLIBS := -lceres -lglog -lpthread

benchmarks/ba/ceres_bal: benchmarks/ba/ceres_bal.cc
	$(CXX) $(CERES_CXXFLAGS) -o $@ $< $(CERES_LDLIBS)

# Installs libceres-dev only when its header is missing, then builds the driver.
ceres:
	test -f /usr/include/ceres/ceres.h || apt-get install -y libceres-dev || \
		(apt-get update && apt-get install -y libceres-dev)
	$(MAKE) benchmarks/ba/ceres_bal

lint: venv
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info torch_imgeom/_C*.so
