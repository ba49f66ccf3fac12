"""
The one packaging step pyproject.toml cannot say: the shipped model, kept at `models/vitastereo-small-synthetic` in
the checkout, goes into the wheel as package data of `vitas_hf.models`, so that an installed vitas-hf finds its
default model offline (`vitas_hf.shipped_model.shipped_model_path`); the Motorcycle pair of `examples/data/motorcycle`
goes in as `vitas_hf.examples`, the app's one-click example (`vitas_hf.app.examples.example_folder`). Everything else
is in pyproject.toml.
"""

from setuptools import find_packages, setup

setup(
    # `motorcycle` is named as a package of its own: setuptools warns about a data folder whose name could be a package
    packages=[*find_packages("src"), "vitas_hf.models", "vitas_hf.examples", "vitas_hf.examples.motorcycle"],
    package_dir={"": "src", "vitas_hf.models": "models", "vitas_hf.examples": "examples/data"},
    package_data={
        "vitas_hf.models": ["vitastereo-small-synthetic/*"],
        "vitas_hf.examples.motorcycle": ["im0.png", "im1.png", "calib.txt"],
    },
)
