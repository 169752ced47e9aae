"""metatune_torch: joint tuning of a quadrotor's geometric controller and ESO by a
hand-written discrete adjoint through the differentiable closed loop.

torch (>= 2.3) is deliberately *not* an install requirement: where none is installed, pip
would resolve it from PyPI, whose Linux wheel is the CUDA build (~20 nvidia-* packages,
GBs). The Makefile installs the CPU build (torch==2.13.0+cpu from PyTorch's CPU index)
first; a GPU user installs the torch build for their CUDA first (README, "Running on a
GPU"). ``pip install .[torch]`` asks pip for any torch >= 2.3 the usual way.
"""
from setuptools import find_packages, setup

setup(
    name="metatune_torch",
    version="0.1.0",
    description="Adjoint-based meta-tuning of SE(3) controller and ESO gains for quadrotors",
    packages=find_packages(include=["metatune_torch", "metatune_torch.*", "px4_bridge", "px4_bridge.*"]),
    # not Python, read from beside the package: PX4's SITL patches and the onboard module's sources
    package_data={"px4_bridge": ["sitl_patches/*.patch", "onboard_px4/src/CMakeLists.txt",
                                 "onboard_px4/src/metatune_onboard/*"]},
    python_requires=">=3.10",
    install_requires=[
        "numpy>=1.24",
        "hydra-core>=1.3",
        "tensorboard>=2.14",
        "pymavlink>=2.4",
        "matplotlib>=3.7",
        "tqdm>=4.60",
    ],
    extras_require={"dev": ["pytest>=7", "pytest-xdist>=3"], "torch": ["torch>=2.3"], "bench": ["jax==0.10.2", "jaxlib==0.10.2"],
                    "ulog": ["pyulog>=1.0"]},
)
