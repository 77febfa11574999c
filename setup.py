"""The one build setting pyproject.toml cannot express: ``conf/`` ships inside the package.

The Hydra configuration stays at the repository root (``conf/``, where the study, the docs and the
tests read it); the wheel (and a plain ``pip install .``) maps that same folder to the package
``aerorl.conf`` (``package_dir``), so an installed ``aerorl-train`` finds it at
``site-packages/aerorl/conf``: no second copy in the repository. ``aerorl.train`` looks for
``aerorl/conf`` first and falls back to ``conf/`` beside the package (a clone or an editable install).
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["aerorl", "aerorl.*"]), "aerorl.conf"],
    package_dir={"aerorl.conf": "conf"},
    package_data={"aerorl": ["py.typed"], "aerorl.cfd": ["flows/*.npz"], "aerorl.conf": ["*.yaml", "*/*.yaml", "*/*/*.yaml"]},
)
