"""The per-frame runtime loop on a bundle: GLSL resample -> ONNX SART (warm-started) -> frame.

A bundle (:func:`defectfix.export.write_bundle`) holds ``sart.onnx``, ``project.onnx``, the
shaders and ``uniforms.json``. :class:`FrameLoop` runs it the way a headset runtime would:

1. the view of the frame is resampled into the panel image m0 by the bundle's shaders on a real
   OpenGL context (:class:`defectfix.gl.GLResampler`, headless EGL);
2. ``sart.onnx`` (onnxruntime) corrects it: input ``panel`` the warm start, ``target`` m0
   (the graph forms the retinal target P m0), output the corrected panel m_hat;
3. m_hat is the frame to show; the next frame starts from its own m0 plus this correction
   (m_hat - m0), or from m_hat itself (see :data:`WARM_STARTS`).

With ``measure=True`` the retinal images ``P m`` of the uncorrected (defective) and corrected
panels are formed by ``project.onnx`` and compared with ``P m0`` (PSNR over the bundle's lit
region), outside the timed part.

The runtime path imports numpy, onnxruntime and moderngl only (and the small defectfix modules
for textures, defect maps and metrics): no torch, no projection builder, no solvers.
"""

from __future__ import annotations

import glob
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DefectfixError, ImageError

__all__ = [
    "WARM_STARTS",
    "BundleError",
    "Bundle",
    "load_bundle",
    "ModelSession",
    "FrameLoop",
    "FrameResult",
    "RuntimeReport",
    "read_frames",
    "run_runtime",
]

log = logging.getLogger(__name__)

#: Warm starts of :class:`FrameLoop`. 'shift' (the default) starts from the new frame's m0 plus
#: the last frame's correction (m_hat - m0): the correction of a panel with fixed defects changes
#: little from frame to frame, so it keeps converging while the content moves. 'previous' feeds
#: the last corrected panel back as it is (best for a still image, but on moving content it
#: starts from the old content). 'none' starts every frame from its own m0 (cold).
WARM_STARTS = ("shift", "previous", "none")
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
_METADATA_PREFIX = "defectfix."  # as defectfix.export.METADATA_PREFIX (that module needs onnx)
_FORMAT = "defectfix-runtime-bundle"


class BundleError(DefectfixError):
    """A runtime bundle is missing files, malformed, or its parts disagree."""


# --------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------


def _session_options(threads: int | None, spin: bool):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads:
        options.intra_op_num_threads = int(threads)
    if not spin:
        # onnxruntime's pool threads busy-wait after a run by default; on a small machine they
        # then take the cores from the GL driver (llvmpipe) that draws the next frame
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


class ModelSession:
    """One ONNX model on onnxruntime's CPU provider, run through an I/O binding.

    Parameters
    ----------
    path : path
        The model (external data, if any, is found beside it whatever the working directory).
    threads : int, optional
        Intra-op threads (default: onnxruntime's, one per physical core).
    spin : bool
        Let the thread pool busy-wait between runs (onnxruntime's default). Off by default
        here: the runtime alternates onnxruntime with the GL driver, which needs the cores.

    Attributes
    ----------
    metadata : dict
        The model's ``defectfix.*`` metadata, prefix removed (values are strings).
    inputs, outputs : dict
        name -> shape.
    """

    def __init__(self, path, *, threads: int | None = None, spin: bool = False):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise BundleError(f"no model {path}")
        try:
            self._session = ort.InferenceSession(str(path.resolve()), _session_options(threads, spin),
                                                 providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise BundleError(f"onnxruntime cannot load {path}: {exc}") from None
        meta = self._session.get_modelmeta().custom_metadata_map
        self.metadata = {k[len(_METADATA_PREFIX):]: v for k, v in meta.items()
                         if k.startswith(_METADATA_PREFIX)}
        self.inputs = {i.name: tuple(i.shape) for i in self._session.get_inputs()}
        self.outputs = {o.name: tuple(o.shape) for o in self._session.get_outputs()}
        self.path = path

    def run(self, *, out: np.ndarray | None = None, **inputs) -> np.ndarray:
        """Run the model on float32 C-contiguous inputs; the (single) output goes to ``out``
        (allocated when not given) with no extra copy."""
        (name, shape), = self.outputs.items()
        if out is None:
            out = np.empty(shape, dtype=np.float32)
        binding = self._session.io_binding()
        for key, array in inputs.items():
            if key not in self.inputs:
                raise BundleError(f"{self.path.name} has no input {key!r}; inputs: {list(self.inputs)}")
            array = np.ascontiguousarray(array, dtype=np.float32)
            if array.shape != self.inputs[key]:
                raise ImageError(f"{self.path.name} input {key!r} must have shape "
                                 f"{self.inputs[key]}, got {array.shape}")
            binding.bind_cpu_input(key, array)
        binding.bind_output(name, "cpu", 0, np.float32, list(shape), out.ctypes.data)
        self._session.run_with_iobinding(binding)
        return out


# --------------------------------------------------------------------------------------------
# Bundle
# --------------------------------------------------------------------------------------------


@dataclass
class Bundle:
    """A loaded runtime bundle (see :func:`load_bundle`).

    Attributes
    ----------
    path : Path
    manifest : dict
        ``uniforms.json``.
    sart : ModelSession
    project : ModelSession
    fixed_mask, fixed_values : ndarray, shape (H, W, 3)
        The defect map (from ``defects.json``), to show the uncorrected panel.
    """

    path: Path
    manifest: dict
    sart: ModelSession
    project: ModelSession
    fixed_mask: np.ndarray = field(repr=False)
    fixed_values: np.ndarray = field(repr=False)

    @property
    def panel_shape(self) -> tuple[int, int]:
        panel = self.manifest["panel"]
        return (int(panel["height_px"]), int(panel["width_px"]))

    @property
    def iterations(self) -> int:
        return int(self.sart.metadata["iterations"])

    @property
    def lit_region(self) -> tuple[slice, slice]:
        (r0, r1), (c0, c1) = self.manifest["retina"]["lit_region"]
        return slice(r0, r1), slice(c0, c1)


def load_bundle(path, *, model: str = "sart.onnx", threads: int | None = None) -> Bundle:
    """Open a bundle and check that its parts belong together.

    Parameters
    ----------
    path : path
        The bundle folder.
    model : str
        The SART model file inside it (a bundle may hold several, e.g. for 1, 3 and 5 iterations).
    threads : int, optional
        onnxruntime intra-op threads.

    Raises
    ------
    BundleError
        If ``uniforms.json`` or a model is missing or malformed, the SART model does not take a
        panel target, or the models' geometry / defect map hashes or panel size disagree with
        ``uniforms.json``.
    """
    from .defects import DefectMap

    root = Path(path)
    manifest_path = root / "uniforms.json"
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise BundleError(f"{root} is not a defectfix bundle: cannot read uniforms.json "
                          f"({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise BundleError(f"{manifest_path} is not valid JSON: {exc}") from None
    if manifest.get("format") != _FORMAT:
        raise BundleError(f"{manifest_path} is not a defectfix bundle manifest "
                          f"(format {manifest.get('format')!r})")
    sart = ModelSession(root / model, threads=threads)
    project = ModelSession(root / manifest["models"]["project"]["file"], threads=threads)
    H, W = int(manifest["panel"]["height_px"]), int(manifest["panel"]["width_px"])
    for session in (sart, project):
        meta = session.metadata
        for key in ("geometry_sha256", "defects_sha256"):
            if meta.get(key) != manifest[key]:
                raise BundleError(f"{session.path.name} was made for another {key.split('_')[0]} "
                                  f"({key} {str(meta.get(key))[:12]}... vs {manifest[key][:12]}... "
                                  "in uniforms.json)")
        if json.loads(meta.get("panel_shape", "null")) != [H, W, 3]:
            raise BundleError(f"{session.path.name} is for a panel {meta.get('panel_shape')}, "
                              f"uniforms.json for {[H, W, 3]}")
    if sart.metadata.get("model") != "sart" or sart.metadata.get("target") != "panel":
        raise BundleError(f"{model} must be a SART model with a panel target (export it with "
                          "target='panel'), got model={sart.metadata.get('model')!r} "
                          f"target={sart.metadata.get('target')!r}")
    defects = DefectMap.read(root / "defects.json", width=W, height=H)
    return Bundle(root, manifest, sart, project, defects.fixed_mask, defects.fixed_values)


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------


def _as_frame(array, source) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] not in (3, 4):
        raise ImageError(f"frame of {source} must be (H, W, 3), got {array.shape}")
    array = array[..., :3]
    if array.dtype == np.uint8:
        return np.ascontiguousarray(array)
    from .texture import as_image

    return as_image(array, name=str(source))


def read_frames(source, *, max_frames: int | None = None):
    """Iterate over the frames of a video, an image folder, a glob pattern or an array file.

    Parameters
    ----------
    source : path or str
        A folder (its images, sorted by name), a glob pattern (``frames/*.png``), one image, a
        ``.npy`` / ``.npz`` array of shape (T, H, W, 3) or (H, W, 3), or a video / animated
        image that imageio can read (GIF out of the box; MP4 and the like need the
        ``imageio[ffmpeg]`` or ``av`` plugin).
    max_frames : int, optional

    Yields
    ------
    ndarray, shape (H, W, 3)
        uint8 as stored for 8-bit sources (uploaded to GL as is), float32 in [0, 1] otherwise.

    Raises
    ------
    ImageError
        If the source does not exist, holds no frames, or cannot be decoded.
    """
    import imageio.v3 as iio

    text = str(source)
    path = Path(text)
    count = 0

    def limited(frames):
        nonlocal count
        for frame in frames:
            if max_frames is not None and count >= max_frames:
                return
            count += 1
            yield frame

    if any(ch in text for ch in "*?[") and not path.exists():
        files = sorted(Path(p) for p in glob.glob(text))
    elif path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
    elif not path.exists():
        raise ImageError(f"no frames at {text}: not a file, folder or matching pattern")
    else:
        files = None
    if files is not None:
        if not files:
            raise ImageError(f"no image files in {text}")
        for file in limited(files):
            try:
                yield _as_frame(iio.imread(file), file)
            except (OSError, ValueError) as exc:
                raise ImageError(f"cannot read frame {file}: {exc}") from None
        return
    if path.suffix.lower() in (".npy", ".npz"):
        data = np.load(path)
        if path.suffix.lower() == ".npz":
            data = data[data.files[0]]
        stack = data[None] if data.ndim == 3 else data
        for frame in limited(stack):
            yield _as_frame(frame, path)
        return
    try:
        if path.suffix.lower() in _IMAGE_SUFFIXES and path.suffix.lower() != ".webp":
            yield from limited([_as_frame(iio.imread(path), path)])
            return
        yield from limited(_as_frame(f, path) for f in iio.imiter(path))
    except (OSError, ValueError, RuntimeError) as exc:
        raise ImageError(f"cannot decode {path} ({exc}); for MP4 and other videos install "
                         "imageio[ffmpeg] or av, or pass a folder of images") from None


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


@dataclass
class FrameResult:
    """One frame of :class:`FrameLoop`.

    Attributes
    ----------
    index : int
    corrected : ndarray, shape (H, W, 3), float32
        m_hat, the panel to show (a buffer the loop reuses two frames later: copy to keep it).
    panel : ndarray, shape (H, W, 3), float32
        m0, the resampled frame (reused likewise).
    timings_ms : dict
        'resample' (upload, GLSL passes, read-back), 'sart' (onnxruntime) and 'total'
        (both plus the warm-start arithmetic).
    psnr_db : dict
        With ``measure``: 'uncorrected' and 'corrected' retinal PSNR against P m0 over the
        lit region.
    """

    index: int
    corrected: np.ndarray = field(repr=False)
    panel: np.ndarray = field(repr=False)
    timings_ms: dict
    psnr_db: dict


class FrameLoop:
    """The per-frame runtime loop on a bundle (GLSL resampling, then ONNX SART).

    Parameters
    ----------
    bundle : Bundle or path
    antialias : {'separable', 'single_pass', 'none'}
        Prefilter of the view (see :class:`defectfix.gl.GLResampler`).
    warm_start : {'shift', 'previous', 'none'}
        See :data:`WARM_STARTS`.
    measure : bool
        Also form the retinal images and their PSNR (outside the timed part).
    model : str
        The SART model file of the bundle (when ``bundle`` is a path).
    threads : int, optional
        onnxruntime intra-op threads.
    context : moderngl.Context, optional
        Share an OpenGL context.
    """

    def __init__(self, bundle, *, antialias: str = "separable", warm_start: str = "shift",
                 measure: bool = True, model: str = "sart.onnx", threads: int | None = None,
                 context=None):
        from .gl import GLResampler

        if warm_start not in WARM_STARTS:
            raise DefectfixError(f"warm_start must be one of {WARM_STARTS}, got {warm_start!r}")
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle, model=model,
                                                                            threads=threads)
        self.warm_start = warm_start
        self.measure = measure
        self.gl = GLResampler(self.bundle.manifest["uniforms"], antialias=antialias, context=context)
        H, W = self.bundle.panel_shape
        # two sets of buffers, alternating: a frame's output is the next one's input
        self._panels = [np.empty((H, W, 3), np.float32) for _ in range(2)]
        self._corrected = [np.empty((H, W, 3), np.float32) for _ in range(2)]
        self._start = np.empty((H, W, 3), np.float32)
        self._index = 0
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (m0, m_hat) of the last frame

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        self.gl.close()

    def reset(self) -> None:
        """Forget the last frame: the next one starts cold."""
        self._last = None

    def process(self, frame) -> FrameResult:
        """Resample, correct and (optionally) measure one frame (a view image, H_v x W_v x 3)."""
        slot = self._index % 2
        panel, corrected = self._panels[slot], self._corrected[slot]
        t0 = time.perf_counter()
        self.gl.resample(frame, out=panel)
        t1 = time.perf_counter()
        if self._last is None or self.warm_start == "none":
            start = panel
        elif self.warm_start == "previous":
            start = self._last[1]
        else:  # shift: m0 + (m_hat_prev - m0_prev)
            last_panel, last_corrected = self._last
            start = np.subtract(last_corrected, last_panel, out=self._start)
            start += panel
        t2 = time.perf_counter()
        self.bundle.sart.run(panel=start, target=panel, out=corrected)
        t3 = time.perf_counter()
        self._last = (panel, corrected)
        timings = {"resample": 1e3 * (t1 - t0), "sart": 1e3 * (t3 - t2), "total": 1e3 * (t3 - t0)}
        psnr = self._psnr(panel, corrected) if self.measure else {}
        result = FrameResult(self._index, corrected, panel, timings, psnr)
        self._index += 1
        return result

    def _psnr(self, panel, corrected) -> dict:
        from .metrics import psnr

        project = self.bundle.project
        box = self.bundle.lit_region
        defective = np.where(self.bundle.fixed_mask, self.bundle.fixed_values, panel)
        reference = project.run(panel=panel)[box]
        return {
            "uncorrected": psnr(reference, project.run(panel=defective)[box]),
            "corrected": psnr(reference, project.run(panel=corrected)[box]),
        }


@dataclass
class RuntimeReport:
    """Per-frame rows of :func:`run_runtime` and their summary.

    Attributes
    ----------
    frames : list of dict
        'frame', 'resample_ms', 'sart_ms', 'total_ms', and with measuring 'psnr_uncorrected_db'
        and 'psnr_corrected_db'.
    iterations : int
        SART iterations per frame (the model's).
    antialias, warm_start : str
    """

    frames: list
    iterations: int
    antialias: str
    warm_start: str

    def summary(self) -> dict:
        """Mean times and frames per second (the first frame, which warms up, left out when
        there are others) and the PSNR of the last frame."""
        rows = self.frames[1:] if len(self.frames) > 1 else self.frames
        mean = {k: float(np.mean([r[k] for r in rows])) for k in ("resample_ms", "sart_ms", "total_ms")}
        out = {"frames": len(self.frames), "iterations": self.iterations,
               "antialias": self.antialias, "warm_start": self.warm_start, **mean,
               "fps": 1e3 / mean["total_ms"] if mean["total_ms"] > 0 else float("inf")}
        last = self.frames[-1]
        for key in ("psnr_uncorrected_db", "psnr_corrected_db"):
            if key in last:
                out[f"last_{key}"] = last[key]
        return out


def run_runtime(bundle_dir, frames, *, antialias: str = "separable", warm_start: str = "shift",
                max_frames: int | None = None, out_dir=None, measure: bool = True,
                model: str = "sart.onnx", threads: int | None = None, progress=None) -> RuntimeReport:
    """Run the whole per-frame loop of a bundle over a clip.

    Parameters
    ----------
    bundle_dir : path
    frames : path, str or iterable of ndarray
        A source for :func:`read_frames`, or the frames themselves.
    antialias, warm_start, measure, model, threads :
        See :class:`FrameLoop`.
    max_frames : int, optional
    out_dir : path, optional
        Write every corrected panel there as ``frame_00000.png`` (8-bit RGB) and the rows as
        ``runtime.json``.
    progress : callable(FrameResult), optional
        Called after every frame.

    Returns
    -------
    RuntimeReport
    """
    source = read_frames(frames, max_frames=max_frames) if isinstance(frames, (str, Path)) else frames
    rows = []
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    with FrameLoop(bundle_dir, antialias=antialias, warm_start=warm_start, measure=measure,
                   model=model, threads=threads) as loop:
        for frame in source:
            if max_frames is not None and len(rows) >= max_frames:
                break
            result = loop.process(frame)
            row = {"frame": result.index, **{f"{k}_ms": v for k, v in result.timings_ms.items()}}
            row.update({f"psnr_{k}_db": v for k, v in result.psnr_db.items()})
            rows.append(row)
            if out is not None:
                import imageio.v3 as iio

                iio.imwrite(out / f"frame_{result.index:05d}.png",
                            np.rint(np.clip(result.corrected, 0, 1) * 255).astype(np.uint8))
            if progress is not None:
                progress(result)
        iterations = loop.bundle.iterations
    if not rows:
        raise ImageError(f"no frames in {frames}")
    report = RuntimeReport(rows, iterations, antialias, warm_start)
    if out is not None:
        from .report import json_safe

        (out / "runtime.json").write_text(json.dumps(json_safe(
            {"summary": report.summary(), "frames": rows}), indent=2) + "\n")
    return report
