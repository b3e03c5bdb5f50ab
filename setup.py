"""Package discovery, with one mapped folder (everything else is in pyproject.toml).

The elastix parameter files live in the top-level ``transforms/`` folder,
where users look for them, and ship inside the wheel as the data-only
package ``itkbiomech.parameter_files``.
"""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["itkbiomech", "itkbiomech.*"]) + ["itkbiomech.parameter_files"],
    package_dir={"itkbiomech.parameter_files": "transforms"},
    package_data={"itkbiomech.parameter_files": ["*.txt", "README.md"]},
)
