"""Install hook: compiles the kernel's batched loops ahead of time (``apf_envs/kernel/aot.py``), so
a fresh process steps an env without compiling it (about 1 minute at install instead of at every
first step). Where numba has no ahead-of-time compiler or the build fails (no C compiler), the
install goes on without the module and the kernel compiles at first use, as numba does."""

import importlib
import os
import pathlib
import sys
import tempfile
import types

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = pathlib.Path(__file__).resolve().parent


def _aot():
    """``apf_envs.kernel.aot``, imported without ``apf_envs/__init__`` (whose dependencies a
    build environment lacks); the jitted path's cache goes to a temporary directory, not the
    package."""
    os.environ.setdefault("NUMBA_CACHE_DIR", tempfile.mkdtemp(prefix="apf-envs-build-"))
    if "apf_envs" not in sys.modules:
        package = types.ModuleType("apf_envs")
        package.__path__ = [str(ROOT / "apf_envs")]
        sys.modules["apf_envs"] = package
    return importlib.import_module("apf_envs.kernel.aot")


class BuildKernel(build_ext):
    """Builds the module with numba's ahead-of-time compiler (``aot.build``) where setuptools
    would build the extension."""

    def build_extension(self, ext):
        target = pathlib.Path(self.get_ext_fullpath(ext.name)).parent
        target.mkdir(parents=True, exist_ok=True)
        try:
            built = _aot().build(target)
        except Exception as exc:  # the module is optional: the kernel then compiles at first use
            print(f"apf-envs: the kernel was not compiled ahead of time ({exc!r}); it compiles at first use",
                  file=sys.stderr)
            return
        print(f"apf-envs: compiled the kernel ahead of time: {built}", file=sys.stderr)


try:
    EXTENSIONS = [Extension(f"apf_envs.kernel.{_aot().module_name()}", sources=[])]
except Exception as exc:  # no numba in the build environment
    print(f"apf-envs: no ahead-of-time kernel ({exc!r})", file=sys.stderr)
    EXTENSIONS = []

setup(ext_modules=EXTENSIONS, cmdclass={"build_ext": BuildKernel})
