"""Build hook: a wheel carries the shipped recipes, datasets and real recordings.

In a checkout they live at the repo root (``recipes/``, ``datasets/``, ``data/real/``); a
non-editable install copies them into the package as ``tmscal/_shipped/``, where
:func:`tmscal.paths.repo_root` finds them. Everything else is in ``pyproject.toml``.
"""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

SHIPPED = ("recipes", "datasets", "data/real")


class BuildWithShipped(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return  # an editable install reads them from the checkout
        root = Path(__file__).resolve().parent
        for d in SHIPPED:
            if (root / d).is_dir():
                shutil.copytree(root / d, Path(self.build_lib) / "tmscal" / "_shipped" / d, dirs_exist_ok=True,
                                ignore=shutil.ignore_patterns("__pycache__", "*.tmp"))


setup(cmdclass={"build_py": BuildWithShipped})
