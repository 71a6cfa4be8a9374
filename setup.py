"""Maps one `decompgrind` namespace onto the user's top-level folders
(shared/, services/, bench/) so import names cannot collide with other
installed packages: services/controller is `decompgrind.services.controller`."""
from setuptools import find_packages, setup

TOPS = ("shared", "services", "bench")
packages = ["decompgrind." + p for p in find_packages(include=[f"{t}*" for t in TOPS] + list(TOPS))]
setup(packages=packages, package_dir={f"decompgrind.{t}": t for t in TOPS})
