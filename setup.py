"""Install torch_imgeom, with its C++ extension ``torch_imgeom._C`` built by default.

Environment variables:
    TORCH_IMGEOM_NO_EXT=1     skip the extension (pure-torch path only).
    TORCH_IMGEOM_FORCE_EXT=1  fail the install if the extension does not build (``make test``
                              and CI set it, so the C++ path is always tested there).
    TORCH_IMGEOM_NATIVE=1     compile for this machine's CPU (-march=native): faster, not portable.

Without FORCE_EXT a failed compilation is reported and the install goes on without the
extension; ``torch_imgeom.cpp_extension_error()`` then says why it is missing.
"""

import os
import sys

from setuptools import find_packages, setup


def _flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def _version() -> str:
    """``torch_imgeom.__version__``, read from its file: one source of truth (no import: torch may
    not be importable yet)."""
    import re

    here = os.path.dirname(os.path.abspath(__file__))
    with open(os.path.join(here, "torch_imgeom", "__init__.py")) as handle:
        match = re.search(r'^__version__ = "([^"]+)"', handle.read(), re.MULTILINE)
    if match is None:
        raise RuntimeError("setup.py: torch_imgeom/__init__.py has no __version__ line")
    return match.group(1)


NO_EXT = _flag("TORCH_IMGEOM_NO_EXT")
FORCE_EXT = _flag("TORCH_IMGEOM_FORCE_EXT")


def _write_series_header() -> None:
    """Regenerate csrc/imgeom_series.h from torch_imgeom/_series.py (the one table)."""
    import importlib.util

    here = os.path.dirname(os.path.abspath(__file__))
    spec = importlib.util.spec_from_file_location("_imgeom_series", os.path.join(here, "torch_imgeom", "_series.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    path = os.path.join(here, "csrc", "imgeom_series.h")
    text = module.cpp_header()
    with open(path, encoding="utf-8") as f:
        if f.read() == text:
            return
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
    print("torch_imgeom: regenerated csrc/imgeom_series.h from torch_imgeom/_series.py", file=sys.stderr)


def _extension_setup() -> dict:
    """ext_modules and cmdclass for the C++ extension, or {} when it is skipped."""
    if NO_EXT:
        if FORCE_EXT:
            raise SystemExit("TORCH_IMGEOM_NO_EXT and TORCH_IMGEOM_FORCE_EXT are both set")
        print("torch_imgeom: TORCH_IMGEOM_NO_EXT=1, not building the C++ extension", file=sys.stderr)
        return {}
    try:
        import torch
        from torch.utils.cpp_extension import BuildExtension, CppExtension
    except Exception as error:
        if FORCE_EXT:
            raise
        print(f"torch_imgeom: torch is not importable ({error}); building without the C++ extension", file=sys.stderr)
        return {}

    _write_series_header()
    # -ffp-contract=off: no fused multiply-adds the source does not write, so that every loop
    # (lanes or one element, a camera broadcast or materialized) rounds each element alike.
    # -Wno-psabi: the lane loops pass 32-byte vectors between inline functions of one copy only;
    # GCC's note that their ABI differs from AVX code's does not apply (csrc/imgeom_lanes.h).
    cxx = ["-O3", "-fno-math-errno", "-ffp-contract=off", "-Wall", "-Wextra", "-Wno-psabi"]
    # torch's headers as system headers: -Wall -Wextra then speak about csrc/ only (GCC ignores
    # the -I of a directory that is also given with -isystem).
    from torch.utils.cpp_extension import include_paths

    for path in include_paths():
        cxx += ["-isystem", path]
    link = []
    # at::parallel_for is a header template: with torch's OpenMP backend its
    # `#pragma omp parallel` only takes effect when this code is compiled with -fopenmp.
    if "ATen parallel backend: OpenMP" in torch.__config__.parallel_info():
        cxx.append("-fopenmp")
        link.append("-fopenmp")
    # The Makefile's builds (make test, make demo) set it: csrc/ compiles without a warning.
    if _flag("TORCH_IMGEOM_WERROR"):
        cxx.append("-Werror")
    if _flag("TORCH_IMGEOM_NATIVE"):
        cxx.append("-march=native")
    # No debug info unless asked for: Python's own CFLAGS carry -g, which made the library 40 MB
    # and its compile about a third longer (refine_kernels.cpp: 30 s with it, 19 s without).
    cxx.append("-g" if _flag("TORCH_IMGEOM_DEBUG_INFO") else "-g0")

    class OptionalBuildExtension(BuildExtension):
        """Report a failed compilation and go on, unless TORCH_IMGEOM_FORCE_EXT is set."""

        def run(self) -> None:
            try:
                super().run()
            except Exception as error:
                if FORCE_EXT:
                    raise
                print(
                    f"torch_imgeom: building the C++ extension failed ({error}); installing without it", file=sys.stderr
                )

        def build_extension(self, ext) -> None:  # noqa: ANN001
            try:
                super().build_extension(ext)
            except Exception as error:
                if FORCE_EXT:
                    raise
                print(f"torch_imgeom: compiling {ext.name} failed ({error}); installing without it", file=sys.stderr)

    extension = CppExtension(
        name="torch_imgeom._C",
        sources=[
            "csrc/imgeom_kernels.cpp",
            "csrc/imgeom_rotation_kernels.cpp",
            "csrc/imgeom_camera_kernels.cpp",
            "csrc/imgeom_fisheye_kernels.cpp",
            "csrc/imgeom_unproject_kernels.cpp",
            "csrc/ba_kernels.cpp",
            "csrc/ba_camera_kernels.cpp",
            "csrc/ba_minimizer.cpp",
            "csrc/refine_kernels.cpp",
        ],
        depends=[
            "csrc/ba_kernels.h",
            "csrc/ba_projections.h",
            "csrc/lm_status.h",
            "csrc/lm_cholesky.h",
            "csrc/imgeom_shapes.h",
            "csrc/imgeom_math.h",
            "csrc/imgeom_loops.h",
            "csrc/imgeom_sleef.h",
            "csrc/imgeom_lanes.h",
            "csrc/imgeom_lane_loops.h",
            "csrc/imgeom_ops.h",
            "csrc/imgeom_cameras.h",
            "csrc/imgeom_unprojections.h",
            "csrc/imgeom_camera_ops.h",
            "csrc/imgeom_series.h",
            "csrc/ba_loops.h",
            "csrc/refine_loops.h",
            "csrc/imgeom_parallel.h",
        ],
        extra_compile_args={"cxx": cxx},
        extra_link_args=link,
    )
    return {"ext_modules": [extension], "cmdclass": {"build_ext": OptionalBuildExtension}}


setup(
    name="torch_imgeom",
    version=_version(),
    description="Imaging-geometry operations for PyTorch with analytic Jacobians",
    packages=find_packages(include=["torch_imgeom", "torch_imgeom.*"]),
    python_requires=">=3.11",  # pyproject.toml's ruff and mypy targets
    install_requires=["torch>=2.4"],
    extras_require={
        # pycolmap (test-only: the camera models' oracle; it pulls only numpy, no torch)
        "test": [
            "pytest",
            "pytest-xdist",
            "hypothesis",
            "numpy",
            "mpmath",
            "kornia",
            "ruff",
            "mypy",
            "matplotlib",
            "pycolmap==4.2.1",
            "cholespy==2.2.0",
        ],
        # bundle_adjust(solver="sparse_schur"): CHOLMOD through cholespy (a wheel, no dependencies)
        "sparse": ["cholespy==2.2.0"],
        # make bench: plots, scipy's and COLMAP's solvers (pycolmap pulls only numpy, no torch)
        "bench": ["matplotlib", "scipy", "pycolmap==4.2.1", "cholespy==2.2.0"],
    },
    **_extension_setup(),
)
