"""``defectfix bench runtime``: the headset runtime on the prototype (issue: runtime deployment).

Four measurements, each interleaved round-robin so that every ratio compares numbers taken at
the same moment of a shared, noisy machine:

1. **SART step**: one iteration of the project's kernels (``solvers.SART`` on scipy CSR, and
   ``solvers.kernels.SARTKernel`` on torch CSR when torch is installed) against the exported
   ONNX model on onnxruntime (1 and 5 unrolled iterations per call).
2. **Runtime loop**: frames per second of the whole per-frame loop (GLSL resampling on the
   headless GL context, then ONNX SART warm-started from the last frame) with 1, 3 and 5
   iterations per frame, with and without the two-pass anti-aliasing prefilter.
3. **Warm starts**: the retinal PSNR of every frame of a short panning clip, for each warm start
   and iteration count.
4. **Figure S.7 on the GL pipeline**: frames per second of resampling alone, resampling + the
   two-pass separable prefilter, and the single-pass non-separable variant.

Writes ``runtime.csv``, ``runtime_psnr.csv``, ``runtime.md`` and ``runtime_psnr.png``.
"""

from __future__ import annotations

import csv
import logging
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["run_runtime_benchmark"]

log = logging.getLogger(__name__)

_ITERATIONS = (1, 3, 5)
_WARM_STARTS = ("shift", "previous", "none")
_GL_MODES = (("none", "resampling alone"), ("separable", "resampling + two-pass separable box"),
             ("single_pass", "single pass, non-separable 2D box (Listing S.4 design)"))


def _clip(view_shape, frames: int, *, step_px: float = 3.0, image: str = "astronaut") -> list:
    """A panning clip: a window of ``view_shape`` sliding ``step_px`` per frame over a bundled
    image scaled to 1.3 x the view (uint8, as a decoded video frame would be)."""
    from skimage.transform import resize

    from ..images import test_image

    H, W = view_shape
    big = resize(test_image(image, aspect=W / H), (round(1.3 * H), round(1.3 * W)), anti_aliasing=True)
    big = np.rint(np.clip(big, 0, 1) * 255).astype(np.uint8)
    span_x, span_y = big.shape[1] - W, big.shape[0] - H
    out = []
    for i in range(frames):
        x = int(round(i * step_px)) % (2 * span_x)
        x = x if x <= span_x else 2 * span_x - x  # bounce back at the edge
        y = int(round(0.3 * i * step_px)) % max(1, span_y)
        out.append(np.ascontiguousarray(big[y:y + H, x:x + W]))
    return out


def _median(values) -> float:
    return float(np.median(values)) if len(values) else float("nan")


def _time_step_kernels(projection, defects, panel, target, onnx_paths, repeats: int, calls: int):
    """Median ms per call of each SART kernel, interleaved."""
    import solvers

    from ..deploy import ModelSession
    from ..pipeline import solver_operator

    H, W = projection.panel_shape
    mask, values = defects.fixed_mask.reshape(-1, 3), defects.fixed_values.reshape(-1, 3)
    target_rows = projection.matrix @ target.reshape(-1, 3)
    kernels = {}

    problem = solvers.Problem(solver_operator(projection), target_rows, mask, values)
    sart = solvers.SART(max_iter=1, tol=0.0, record_objective=False)
    state = {"s": sart.init_state(problem, panel.reshape(-1, 3))}
    state["x"] = state["s"].x

    def scipy_step():
        state["x"], state["s"] = sart.update(state["x"], state["s"], problem)

    kernels["solvers.SART (scipy CSR)"] = (1, scipy_step)
    try:
        from solvers.kernels import SARTKernel, TorchCSROperator, torch_available

        if torch_available():
            fused = SARTKernel(solvers.Problem(TorchCSROperator(projection.matrix), target_rows, mask, values))
            xt = fused.start(panel.reshape(-1, 3))
            kernels["solvers.kernels.SARTKernel (torch CSR)"] = (1, lambda: fused.step(xt))
    except ImportError as exc:  # the performance issue's module is optional here
        log.info("no torch kernel: %s", exc)
    out = np.empty((H, W, 3), np.float32)
    for k, path in onnx_paths.items():
        session = ModelSession(path)
        kernels[f"ONNX, {k} iteration(s) per call (onnxruntime)"] = (
            k, lambda s=session: s.run(panel=panel, target=target, out=out))
    samples = {name: [] for name in kernels}
    for name, (_, fn) in kernels.items():  # warm up
        fn()
    for _ in range(repeats):
        for name, (_, fn) in kernels.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            samples[name].append(1e3 * (time.perf_counter() - t0) / calls)
    return {name: {"iterations": kernels[name][0], "ms_per_call": _median(v), "samples": v}
            for name, v in samples.items()}


def _loops(bundles, *, antialias_modes, warm_starts, measure, context):
    from ..deploy import FrameLoop

    return {(k, aa, ws): FrameLoop(bundles[k], antialias=aa, warm_start=ws, measure=measure,
                                   context=context)
            for aa in antialias_modes for k in bundles for ws in warm_starts}


def _run_round_robin(loops, clip):
    rows = {key: [] for key in loops}
    for index, frame in enumerate(clip):
        for key, loop in loops.items():
            result = loop.process(frame)
            rows[key].append({"frame": index, **{f"{k}_ms": v for k, v in result.timings_ms.items()},
                              **{f"psnr_{k}_db": v for k, v in result.psnr_db.items()}})
    for loop in loops.values():
        loop.close()
    return rows


def _time_gl_modes(geometry, clip, repeats: int, context):
    from ..deploy import GLResampler

    runners = {mode: GLResampler(geometry, antialias=mode, context=context) for mode, _ in _GL_MODES}
    samples = {mode: [] for mode in runners}
    readback = []
    out = np.empty(runners["none"].panel_shape + (3,), np.float32)
    for runner in runners.values():  # compile and warm up
        runner.render(clip[0])
        runner.finish()
    for r in range(repeats):
        for frame in clip:
            for mode, runner in runners.items():
                t0 = time.perf_counter()
                runner.render(frame)
                runner.finish()
                samples[mode].append(1e3 * (time.perf_counter() - t0))
            t0 = time.perf_counter()
            runners["none"].read(out=out)
            readback.append(1e3 * (time.perf_counter() - t0))
    taps = runners["separable"]._taps()
    for runner in runners.values():
        runner.close()
    return {mode: _median(v) for mode, v in samples.items()}, _median(readback), taps


def run_runtime_benchmark(out_dir: Path, *, geometry=None, view_shape=(720, 1280), frames: int = 30,
                          repeats: int = 5, calls: int = 3, density_multiplier: float = 10.0,
                          seed: int = 0, progress=None) -> dict:
    """Run the four measurements and write the result files under ``out_dir``.

    Parameters
    ----------
    out_dir : path
    geometry : DisplayGeometry, optional
        Default the prototype.
    view_shape : (int, int)
        View (source frame) size (rows, columns); default 720 x 1280, one eye of a 720p
        stereoscopic source (the seed's Sony HMZ-T1 shows 1280 x 720 per eye).
    frames : int
        Clip length.
    repeats, calls : int
        Rounds and calls per round of the step timing (medians are reported); ``repeats``
        passes over the clip for the GL timing.
    density_multiplier : float
        Defect density, a multiple of ISO 13406-2 class IV (10: the seed's Figure S.13).

    Returns
    -------
    dict
        Everything that went into the files.
    """
    from ..defects import DefectMap
    from ..deploy import create_context, export_sart, load_bundle, write_bundle
    from ..optics import DisplayGeometry
    from ..pupils import projection_for

    say = progress or (lambda text: log.info(text))
    geometry = geometry or DisplayGeometry.prototype()
    load_before = os.getloadavg()
    started = time.perf_counter()
    defects = DefectMap.simulate(geometry.display_width_px, geometry.display_height_px,
                                 density_multiplier=density_multiplier, seed=seed)
    projection = projection_for(geometry)
    clip = _clip(view_shape, frames)
    context = create_context()
    info = {
        "gl_renderer": context.info["GL_RENDERER"],
        "gl_version": context.info["GL_VERSION"],
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
    }
    with tempfile.TemporaryDirectory(prefix="defectfix-bench-runtime-") as tmp:
        tmp = Path(tmp)
        say("exporting the bundle and the 1 / 3 / 5 iteration models")
        write_bundle(geometry, defects, tmp, iterations=1, projection=projection)
        models = {1: tmp / "sart.onnx"}
        for k in _ITERATIONS[1:]:
            export_sart(geometry, defects, tmp / f"sart-{k}.onnx", iterations=k, target="panel",
                        projection=projection)
            models[k] = tmp / f"sart-{k}.onnx"
        bundles = {k: load_bundle(tmp, model=path.name) for k, path in models.items()}

        from ..deploy import GLResampler

        with GLResampler(geometry, context=context) as gl:
            m0 = gl.resample(clip[0])
        start = np.where(defects.fixed_mask, defects.fixed_values, m0).astype(np.float32)
        say("timing one SART step: scipy, torch and ONNX kernels")
        step = _time_step_kernels(projection, defects, start, m0,
                                  {k: models[k] for k in (1, 5)}, repeats, calls)

        say("timing the runtime loop (1 / 3 / 5 iterations, with and without anti-aliasing)")
        loop_rows = _run_round_robin(
            _loops(bundles, antialias_modes=("none", "separable"), warm_starts=("shift",),
                   measure=False, context=context), clip)
        say("retinal PSNR per frame for each warm start")
        psnr_rows = _run_round_robin(
            _loops(bundles, antialias_modes=("separable",), warm_starts=_WARM_STARTS, measure=True,
                   context=context), clip)
    say("timing the GL pipeline (Figure S.7)")
    gl_ms, readback_ms, taps = _time_gl_modes(geometry, clip[:min(len(clip), 10)], repeats, context)
    context.release()
    load_after = os.getloadavg()

    results = {
        "geometry": geometry, "view_shape": tuple(view_shape), "frames": frames, "info": info,
        "projection": {"shape": projection.matrix.shape, "nnz": int(projection.matrix.nnz)},
        "defects": defects.counts(), "step": step, "loop": loop_rows, "psnr": psnr_rows,
        "gl_ms": gl_ms, "readback_ms": readback_ms, "taps": taps,
        "load_average": {"before": load_before, "after": load_after},
        "seconds": time.perf_counter() - started,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_csv(results, out_dir)
    (out_dir / "runtime.md").write_text(_markdown(results))
    _plot(psnr_rows, out_dir / "runtime_psnr.png", frames)
    return results


def _loop_summary(rows) -> dict:
    timed = rows[1:] if len(rows) > 1 else rows  # the first frame compiles shaders and warms up
    mean = {k: float(np.mean([r[k] for r in timed])) for k in ("resample_ms", "sart_ms", "total_ms")}
    return {**mean, "fps": 1e3 / mean["total_ms"]}


def _write_csv(results, out_dir: Path) -> None:
    rows = []
    for name, entry in results["step"].items():
        per_iteration = entry["ms_per_call"] / entry["iterations"]
        rows.append({"section": "sart_step", "name": name, "iterations": entry["iterations"],
                     "metric": "ms_per_iteration", "value": per_iteration})
    for (k, aa, ws), frames in results["loop"].items():
        for metric, value in _loop_summary(frames).items():
            rows.append({"section": "runtime_loop", "name": f"antialias={aa} warm_start={ws}",
                         "iterations": k, "metric": metric, "value": value})
    for mode, ms in results["gl_ms"].items():
        rows.append({"section": "gl_figure_s7", "name": mode, "iterations": "",
                     "metric": "ms_per_frame", "value": ms})
    with open(out_dir / "runtime.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["section", "name", "iterations", "metric", "value"])
        writer.writeheader()
        writer.writerows(rows)
    with open(out_dir / "runtime_psnr.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["iterations", "warm_start", "frame", "psnr_uncorrected_db", "psnr_corrected_db"])
        for (k, _, ws), frames in results["psnr"].items():
            for r in frames:
                writer.writerow([k, ws, r["frame"], f"{r['psnr_uncorrected_db']:.4f}",
                                 f"{r['psnr_corrected_db']:.4f}"])


def _markdown(results) -> str:
    g = results["geometry"]
    H, W = g.display_height_px, g.display_width_px
    Hv, Wv = results["view_shape"]
    info, load = results["info"], results["load_average"]
    step = results["step"]
    torch_name = next((n for n in step if "torch" in n), None)
    base_name = torch_name or next(iter(step))
    base = step[base_name]["ms_per_call"] / step[base_name]["iterations"]
    lines = [
        "# Runtime deployment benchmark",
        "",
        f"Panel {W} x {H} ({g.name}), P {results['projection']['shape'][0]} x "
        f"{results['projection']['shape'][1]} with {results['projection']['nnz']:,} nonzeros, "
        f"{results['defects']['type1']} hot / {results['defects']['type2']} dead / "
        f"{results['defects']['type3']} stuck sub-pixels; views {Wv} x {Hv} (uint8), a "
        f"{results['frames']}-frame panning clip. GL: {info['gl_renderer']} ({info['gl_version']}); "
        f"{info['cpu_count']} CPUs. Load average {load['before'][0]:.1f} before, "
        f"{load['after'][0]:.1f} after: the machine is shared, so absolute times move from run to "
        "run; every ratio below compares numbers measured in the same run, interleaved.",
        "",
        "## SART step: ONNX (onnxruntime) vs the project's kernels",
        "",
        f"| kernel | iterations per call | ms per call (median) | ms per iteration | vs {base_name.split(' (')[0]} |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, entry in step.items():
        per = entry["ms_per_call"] / entry["iterations"]
        lines.append(f"| {name} | {entry['iterations']} | {entry['ms_per_call']:.1f} | {per:.1f} | "
                     f"{per / base:.2f}x |")
    onnx = {e["iterations"]: e["ms_per_call"] for n, e in step.items() if n.startswith("ONNX")}
    if 1 in onnx and 5 in onnx:
        marginal = (onnx[5] - onnx[1]) / 4
        lines += ["", f"Marginal cost of one more unrolled ONNX iteration: {marginal:.1f} ms "
                      f"((5-iteration call - 1-iteration call) / 4); the rest of a call "
                      f"({onnx[1] - marginal:.1f} ms) is the per-call work on the whole panel "
                      "(projecting the input, forming P m0, assembling the output)."]
    lines += [
        "",
        "## Runtime loop: GLSL resample -> ONNX SART (warm start: shift, the last correction)",
        "",
        "| anti-aliasing | SART iterations per frame | resample ms | SART ms | total ms | frames per second | 60 fps? |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for (k, aa, ws), frames in sorted(results["loop"].items(), key=lambda kv: (kv[0][1], kv[0][0])):
        s = _loop_summary(frames)
        lines.append(f"| {aa} | {k} | {s['resample_ms']:.1f} | {s['sart_ms']:.1f} | {s['total_ms']:.1f} | "
                     f"{s['fps']:.1f} | {'yes' if s['fps'] >= 60 else 'no'} |")
    lines += ["", "Mean over the clip without its first frame (shader compilation, warm-up); "
                  "'resample' is upload + GLSL passes + float read-back, 'SART' the onnxruntime call."]
    lines += [
        "",
        "## Warm starts: retinal PSNR per frame (dB, against P m0, two-pass anti-aliasing)",
        "",
    ]
    psnr = results["psnr"]
    frames_n = len(next(iter(psnr.values())))
    shown = sorted({0, 1, 2, 4, 9, 19, frames_n - 1} & set(range(frames_n)))
    lines.append("| iterations | warm start | uncorrected (mean) | " +
                 " | ".join(f"frame {i}" for i in shown) + " | mean over the clip |")
    lines.append("|---:|---|---:|" + "---:|" * len(shown) + "---:|")
    for (k, _, ws), rows in sorted(psnr.items(), key=lambda kv: (kv[0][0], _WARM_STARTS.index(kv[0][2]))):
        corrected = [r["psnr_corrected_db"] for r in rows]
        lines.append(f"| {k} | {ws} | {np.mean([r['psnr_uncorrected_db'] for r in rows]):.2f} | " +
                     " | ".join(f"{corrected[i]:.2f}" for i in shown) + f" | {np.mean(corrected):.2f} |")
    lines += ["", "Every frame of the clip in `runtime_psnr.csv`; plotted in `runtime_psnr.png`. "
                  "'shift': start from the new m0 plus the last correction (m_hat - m0); "
                  "'previous': from the last corrected panel as it is; 'none': cold, from the new m0."]
    gl = results["gl_ms"]
    lines += [
        "",
        f"## Figure S.7 on the GL pipeline ({W} x {H} panel, {Wv} x {Hv} view)",
        "",
        "| shader path | ms per frame (median) | frames per second | relative frame rate |",
        "|---|---:|---:|---:|",
    ]
    for mode, label in _GL_MODES:
        lines.append(f"| {label} | {gl[mode]:.1f} | {1e3 / gl[mode]:.1f} | {gl['none'] / gl[mode]:.2f} |")
    tx, ty = results["taps"]
    lines += ["", f"Per frame: upload, draw(s) and `glFinish` (no read-back; reading the float panel "
                  f"back takes {results['readback_ms']:.1f} ms more). Eq. S.2 box: {tx} x {ty} taps: the "
                  f"separable path does {tx} + {ty} taps per view texel, the single pass {tx * ty} per "
                  "panel pixel. The seed (Figure S.7, a GPU, Doom 3 capped at 120 fps) found the "
                  "non-separable filter halves the frame rate and the separable one costs little; "
                  "here the renderer is "
                  f"{info['gl_renderer']}, which runs the shaders on the CPU.",
              "", f"Run time {results['seconds']:.0f} s. Command: `defectfix bench runtime` "
                  "(or `python benchmarks/runtime.py`).", ""]
    return "\n".join(lines)


def _plot(psnr_rows, path: Path, frames: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    styles = {"shift": "-", "previous": "--", "none": ":"}
    colours = {1: "tab:blue", 3: "tab:orange", 5: "tab:green"}
    uncorrected = None
    for (k, _, ws), rows in sorted(psnr_rows.items()):
        ax.plot([r["frame"] for r in rows], [r["psnr_corrected_db"] for r in rows], styles[ws],
                color=colours.get(k, "k"), label=f"{k} it/frame, warm start {ws}")
        uncorrected = rows
    if uncorrected:
        ax.plot([r["frame"] for r in uncorrected], [r["psnr_uncorrected_db"] for r in uncorrected],
                color="grey", label="uncorrected (defective panel)")
    ax.set_xlabel("frame")
    ax.set_ylabel("retinal PSNR vs P m0 (dB)")
    ax.set_title(f"Warm-started SART across a {frames}-frame panning clip")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
