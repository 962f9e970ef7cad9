"""Packages of crowdflow (the metadata is in pyproject.toml).

`configs/` and `pipelines/` stay at the top level of the repository, where users read and edit
them, and ship inside the package as `crowdflow.configs` and `crowdflow.pipelines`, in a wheel
and in an editable install alike; `crowdflow.resources` reads them with importlib.resources.
"""

from setuptools import find_packages, setup

DATA_PACKAGES = {"crowdflow.configs": "configs", "crowdflow.pipelines": "pipelines"}

setup(packages=find_packages(include=["crowdflow", "crowdflow.*"]) + list(DATA_PACKAGES),
      package_dir=DATA_PACKAGES)
