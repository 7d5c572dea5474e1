"""Ship the example configs and bench phantoms (etc/) inside the wheel as vistad/etc/, so an
installed vistad runs its simulated bench and `vistad init` outside the repository. Everything
else is in pyproject.toml."""

from pathlib import Path
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

ETC = Path(__file__).resolve().parent / "etc"


class BuildPyWithEtc(build_py):
    def run(self) -> None:
        super().run()
        dst = Path(self.build_lib) / "vistad" / "etc"
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(ETC, dst, ignore=shutil.ignore_patterns("*.token", "__pycache__"))


setup(cmdclass={"build_py": BuildPyWithEtc})
