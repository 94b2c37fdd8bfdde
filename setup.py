"""Build of the compiled parts of the package: the native kernels ``solvers._native._kernels`` and
``solvers._native._build`` (building a new operator's sparse arrays), and the C reference decoder
of the firmware table ``defectfix.compiled._decoder._dfc`` (linked with libzstd).

Everything else (metadata, dependencies, packages) lives in ``pyproject.toml``; setuptools reads
both. ``pip install -e .`` (or a wheel build) compiles the extension with the C compiler Python
was built with; OpenMP is used when that compiler accepts ``-fopenmp`` (GCC, Clang with libomp),
else the kernels run on one thread. No ``-march=native``: the baseline objects run on any CPU of
the architecture and ``kernels_avx2.c`` carries its own target pragma, chosen at run time.

The extensions are optional: without a working compiler the install still succeeds and
``solvers.native.available()`` is False (the solvers then fall back to torch or scipy); without
libzstd's headers (Debian ``libzstd-dev``) only the reference decoder is missing, and its tests skip.
"""

import os
import tempfile

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

_SOURCES = ["module.c", "kernels_baseline.c", "kernels_avx2.c"]
_DECODER = os.path.join("defectfix", "compiled", "_decoder")


def _compiler_accepts(compiler, flag: str) -> bool:
    """Whether ``compiler`` compiles and links a small OpenMP program with ``flag``."""
    with tempfile.TemporaryDirectory() as tmp:
        source = os.path.join(tmp, "probe.c")
        with open(source, "w") as f:
            f.write("#include <omp.h>\nint main(void) { return omp_get_max_threads() > 0 ? 0 : 1; }\n")
        try:
            objects = compiler.compile([source], output_dir=tmp, extra_postargs=[flag])
            compiler.link_executable(objects, "probe", output_dir=tmp, extra_postargs=[flag])
        except Exception:  # CompileError, LinkError, a missing compiler: no OpenMP
            return False
    return True


class BuildNative(build_ext):
    """``build_ext`` that adds optimisation and, where the compiler has it, OpenMP."""

    def build_extensions(self):
        if self.compiler.compiler_type == "msvc":
            compile_args, link_args = ["/O2", "/openmp"], []
        else:
            compile_args = ["-O3", "-fno-tree-vectorize", "-ffp-contract=fast", "-fno-math-errno", "-std=gnu11"]
            link_args = []
            if _compiler_accepts(self.compiler, "-fopenmp"):
                compile_args.append("-fopenmp")
                link_args.append("-fopenmp")
            else:
                self.announce("solvers._native: the compiler has no OpenMP, kernels run on one thread", level=3)
        for ext in self.extensions:
            ext.extra_compile_args = compile_args + list(ext.extra_compile_args or [])
            ext.extra_link_args = link_args + list(ext.extra_link_args or [])
        super().build_extensions()


setup(
    ext_modules=[
        Extension(
            "solvers._native._kernels",
            sources=[os.path.join("solvers", "_native", name) for name in _SOURCES],
            depends=[os.path.join("solvers", "_native", name) for name in ("kernels.h", "kernels_impl.h")],
            optional=True,
        ),
        # the construction kernels of a new operator (pair runs, compaction + transpose)
        Extension(
            "solvers._native._build",
            sources=[os.path.join("solvers", "_native", "build.c")],
            optional=True,
        ),
        # the firmware table's C reference decoder (docs/firmware-format.md); needs libzstd's headers
        Extension(
            "defectfix.compiled._decoder._dfc",
            sources=[os.path.join(_DECODER, name) for name in ("dfc.c", "module.c")],
            depends=[os.path.join(_DECODER, "dfc.h")],
            libraries=["zstd"],
            optional=True,
        ),
    ],
    cmdclass={"build_ext": BuildNative},
)
