"""Old import path of the per-frame runtime, now :mod:`defectfix.deploy.runtime`.

Kept while ``defectfix.commands`` imports it; new code imports from :mod:`defectfix.deploy`.
"""

from .deploy.bundle import Bundle, BundleError, ModelSession, load_bundle
from .deploy.runtime import WARM_STARTS, FrameLoop, FrameResult, RuntimeReport, read_frames, run_runtime

__all__ = ["WARM_STARTS", "BundleError", "Bundle", "load_bundle", "ModelSession", "FrameLoop",
           "FrameResult", "RuntimeReport", "read_frames", "run_runtime"]
