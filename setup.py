"""
The one packaging step pyproject.toml cannot say: the shipped model, kept at `models/vitastereo-small-synthetic` in
the checkout, goes into the wheel as package data of `vitas_hf.models`, so that an installed vitas-hf finds its
default model offline (`vitas_hf.shipped_model.shipped_model_path`). Everything else is in pyproject.toml.
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages("src"), "vitas_hf.models"],
    package_dir={"": "src", "vitas_hf.models": "models"},
    package_data={"vitas_hf.models": ["vitastereo-small-synthetic/*"]},
)
