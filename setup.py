"""Builds jpbf's compiled kernels (jpbf/native/*.cc: neighbour search, density iterations)
at install time.

Everything else is declared in pyproject.toml. The library is a plain shared object loaded
with ctypes and registered with `jax.ffi`; it needs only the XLA FFI headers, which jaxlib
ships (a build requirement). Without a C++ compiler or the headers the build is skipped
with a warning and jpbf falls back to its pure-JAX search and pair passes.
"""

import importlib.util
import os
import platform
import shutil
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


def ffi_include_dir() -> str | None:
    """jaxlib's include folder (what `jax.ffi.include_dir()` returns), without importing jax."""
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or not spec.submodule_search_locations:
        return None
    include = Path(list(spec.submodule_search_locations)[0]) / "include"
    return str(include) if (include / "xla" / "ffi" / "api" / "ffi.h").is_file() else None


class OptionalBuildExt(build_ext):
    """A failed or impossible native build warns instead of failing the install."""

    def run(self):
        self._failed = set()
        if ffi_include_dir() is None:
            self._skip("jaxlib's XLA FFI headers were not found")
            self.extensions = []
        super().run()

    def build_extension(self, ext):
        # Each library's objects in a folder of its own: they share their sources.
        shared_temp, self.build_temp = self.build_temp, os.path.join(self.build_temp, ext.name)
        try:
            super().build_extension(ext)
        except Exception as error:  # compiler missing or failing: keep the pure-JAX install
            self._skip(f"{type(error).__name__}: {error}", ext.name)
            self._failed.add(ext.name)
        finally:
            self.build_temp = shared_temp

    # What the install copies (in place for editable installs): only what was built.
    def _built_only(self):
        self.extensions = [e for e in self.extensions if e.name not in getattr(self, "_failed", ())]

    def copy_extensions_to_source(self):
        """In-place copy for editable installs, by rename: a process that has the old library
        loaded keeps its (unchanged) file instead of seeing it rewritten under it."""
        self._built_only()
        build_py = self.get_finalized_command("build_py")
        for ext in self.extensions:
            filename = self.get_ext_filename(self.get_ext_fullname(ext.name))
            package = ".".join(ext.name.split(".")[:-1])
            dest = Path(build_py.get_package_dir(package)) / Path(filename).name
            staged = dest.with_name(dest.name + ".tmp")
            shutil.copyfile(Path(self.build_lib) / filename, staged)
            staged.chmod(0o755)
            os.replace(staged, dest)

    def get_outputs(self):
        self._built_only()
        return super().get_outputs()

    def get_output_mapping(self):
        self._built_only()
        return super().get_output_mapping()

    def get_export_symbols(self, ext):
        return []  # loaded with ctypes, not imported: no PyInit_ symbol

    @staticmethod
    def _skip(why: str, name: str = "jpbf.native._jpbf_native"):
        what = (
            "the pure-JAX backends still work"
            if name == "jpbf.native._jpbf_native"
            else "the build for every CPU still works"
        )
        print(f"warning: {name} not built ({why}); {what}", file=sys.stderr)


include = ffi_include_dir()
# -O3 but no -march: the wheel or editable build may run on another CPU. No code here reads
# the floating-point exception flags: without -ftrapping-math the compiler may run loops with
# selects several values at a time (the results are the same).
compile_args = ["-O3", "-g0", "-std=c++17", "-pthread", "-fno-math-errno", "-fno-trapping-math"]
compile_args += ["-isystem", include] if include else []


# One file per kernel: the search, the density passes and their VJP, XSPH, the frame's pass,
# the bodies' fields (pairs.h holds what the pair kernels share).
SOURCES = ("neighbors", "passes", "passes_vjp", "xsph", "frame", "fields")


def native_library(name: str, extra: list[str]) -> Extension:
    return Extension(
        f"jpbf.native.{name}",
        sources=[f"jpbf/native/{name}.cc" for name in SOURCES],
        depends=[f"jpbf/native/{name}.h" for name in ("grid", "threads", "pairs")],
        language="c++",
        extra_compile_args=compile_args + extra,
        extra_link_args=["-pthread"],
    )


libraries = [native_library("_jpbf_native", [])]
if platform.machine().lower() in ("x86_64", "amd64"):
    # The same sources for CPUs with AVX2, loaded where the CPU has it (jpbf/native). Without
    # FMA contraction, so that every sum is rounded as in the build above: equal to the bit.
    libraries.append(native_library("_jpbf_native_avx2", ["-mavx2", "-ffp-contract=off"]))

setup(ext_modules=libraries, cmdclass={"build_ext": OptionalBuildExt})
