"""Specs the tests use: a fixed count of SART iterations reproduces the pre-certificate default
(``--solver sart --iterations N``), so tests about other things stay fast and deterministic."""

from defectfix.spec import CorrectionSpec, StoppingRule


def fixed_sart(iterations: int, **fields) -> CorrectionSpec:
    """SART for exactly ``iterations`` iterations (nothing proven), other fields as given."""
    return CorrectionSpec(solver="sart", stop=StoppingRule.fixed(iterations), **fields)
