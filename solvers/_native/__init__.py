"""C sources of the native sparse kernels; the compiled module is ``_kernels`` (see
:mod:`solvers.native`, the public face)."""
