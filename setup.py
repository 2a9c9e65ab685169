"""Build hook: a wheel carries the project's data folders (annotate/, pipelines/, schemas/) inside
the package as goalgrasp_data/_shipped/, where goalgrasp_data.resources finds them. Everything
else is in pyproject.toml."""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
SHIPPED = ("annotate", "pipelines", "schemas")


class BuildWithData(build_py):
    def run(self):
        super().run()
        if self.editable_mode:
            return
        dest = Path(self.build_lib) / "goalgrasp_data" / "_shipped"
        for name in SHIPPED:
            shutil.rmtree(dest / name, ignore_errors=True)
            shutil.copytree(ROOT / name, dest / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))


setup(cmdclass={"build_py": BuildWithData})
