"""Build hook: ship the top-level catalogues (envs/, agents/, datasets/, suites/) as package data.

The catalogues sit at the repository's top level so that readers find them; a non-editable
install copies them into ``pldt_bench/_catalog/`` where ``pldt_bench.paths`` looks first.
Everything else about the build lives in pyproject.toml.
"""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

CATALOG_DIRS = ("envs", "agents", "datasets", "suites")
# .npz: the medium-replay buffers (datasets/replay/), which no policy can regenerate.
CATALOG_SUFFIXES = {".toml", ".json", ".safetensors", ".md", ".npz"}
# Parked zoo training runs (checkpoints for resuming on another machine) stay in the repository.
EXCLUDED = ("datasets/zoo-runs",)


class BuildPyWithCatalog(build_py):
    def run(self) -> None:
        super().run()
        root = Path(__file__).parent
        target = Path(self.build_lib) / "pldt_bench" / "_catalog"
        for name in CATALOG_DIRS:
            for src in sorted((root / name).rglob("*")):
                rel = src.relative_to(root).as_posix()
                if rel.startswith(EXCLUDED):
                    continue
                if src.is_file() and src.suffix in CATALOG_SUFFIXES:
                    dst = target / src.relative_to(root)
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(src, dst)


setup(cmdclass={"build_py": BuildPyWithCatalog})
