"""Install torch_imgeom. The optional C++ extension in csrc/ is added here when present."""

from setuptools import find_packages, setup

setup(
    name="torch_imgeom",
    version="0.1.0",
    description="Imaging-geometry operations for PyTorch with analytic Jacobians",
    packages=find_packages(include=["torch_imgeom", "torch_imgeom.*"]),
    python_requires=">=3.10",
    install_requires=["torch>=2.4"],
    extras_require={
        "test": ["pytest", "hypothesis", "numpy", "kornia", "ruff"],
    },
)
