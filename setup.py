"""The packages of the distribution, with the experiment configs as package data: the top-level configs/
folder is mapped to the package ``vlndist.configs`` (one copy of every YAML, found by name by
``vlndist train --config NAME`` and listed by ``vlndist configs``); the web viewer's page, script and style
ship in ``vlndist/serve/viewer_static``. Everything else is in pyproject.toml."""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["vlndist*", "actors*", "learner*"]) + ["vlndist.configs"],
    package_dir={"vlndist.configs": "configs"},
    package_data={"vlndist.configs": ["*.yaml"], "vlndist.serve": ["viewer_static/*"]},
)
