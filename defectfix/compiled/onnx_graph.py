"""The ONNX model of a compiled correction: gather, sparse product as gathers, clamp, SART.

Input ``frame`` (H, W, 3) float32, the frame m0; output ``next_panel`` (H, W, 3) float32, what
:meth:`defectfix.compiled.CompiledCorrection.apply` returns for ``iterations`` = 0, 1 or 2:

1. ``e = d - m0[D]``: one GatherElements of the frame at the L defective sub-pixels;
2. ``C_K e``: C's rows in the padded gather layout of :mod:`defectfix.deploy.onnx_graph`
   (one GatherElements of ``e`` per bucket, a Mul by the coefficients and a ReduceSum), added to
   the frame's values at those rows;
3. the panel: the clamped frame with the clamped corrected rows and the stuck values put in by
   one ScatterElements, exactly as ``apply`` does in NumPy;
4. with ``iterations`` > 0, the SART model of :func:`defectfix.deploy.onnx_graph.sart_model`
   (target kind 'panel', fed the same frame) appended, warm-started from step 3.

Needs ``onnx`` (imported here, where the graph is built).
"""

from __future__ import annotations

import json

import numpy as np

from .correction import CompiledCorrection, CompiledCorrectionError

__all__ = ["compiled_model", "write_compiled_models", "MAX_ITERATIONS"]

#: The most clipped SART iterations the model appends (the compiled step stands for the rest).
MAX_ITERATIONS = 2


def compiled_model(compiled: CompiledCorrection, *, iterations: int = 0, projection=None,
                   opset: int | None = None, growth: float = 1.2, metadata: dict | None = None):
    """The ONNX model applying ``compiled`` to a frame, then ``iterations`` clipped SART iterations.

    Parameters
    ----------
    compiled : CompiledCorrection
    iterations : int, optional
        0 to :data:`MAX_ITERATIONS` SART iterations after the compiled step (default 0).
    projection : Projection, EyeboxProjection or sparse matrix, optional
        The P for those iterations (default the one ``compiled`` was compiled with; a loaded
        operator needs it). Must be the P it was compiled for.
    opset : int, optional
        ONNX opset (default that of :mod:`defectfix.deploy.onnx_graph`).
    growth : float
        Bucket ratio of the gather layout.
    metadata : dict, optional
        More ``defectfix.*`` metadata entries (a bundle's geometry and defect-map hashes).

    Returns
    -------
    onnx.ModelProto
        Input ``frame`` (H, W, 3), output ``next_panel`` (H, W, 3), both float32.

    Raises
    ------
    CompiledCorrectionError
        For ``iterations`` outside [0, MAX_ITERATIONS] or iterations without the compiled-for P.
    """
    from ..deploy.onnx_graph import DEFAULT_OPSET, GraphBuilder, float_tensor, gather_layout, sart_model

    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) \
            or not 0 <= iterations <= MAX_ITERATIONS:
        raise CompiledCorrectionError(f"iterations must be an integer in [0, {MAX_ITERATIONS}], got {iterations!r}")
    opset = DEFAULT_OPSET if opset is None else int(opset)
    H, W = compiled.panel_shape
    size = H * W * 3
    g = GraphBuilder()
    frame = g.op("Reshape", "frame", g.shape(size), name="frame_flat")
    defect_index = compiled.defect_index
    stuck = g.const("defect_values", compiled.defect_values.astype(np.float32))
    wanted = g.op("GatherElements", frame, g.const("defect_entries", defect_index.astype(np.int32)),
                  axis=0, name="frame_at_defects")
    error = g.op("Sub", stuck, wanted, name="defect_error")
    layout = gather_layout(compiled.matrix, growth=growth)
    rows = compiled.rows[layout.lines]          # the sub-pixel of each product position
    lower, upper = g.const("lower", np.float32(0.0)), g.const("upper", np.float32(1.0))
    # The panel: the clamped frame with the corrected rows (clamped) and the stuck values
    # scattered in. One ScatterElements over the frame touches only those R + L entries: the
    # panel-sized work is one clamp and one copy (a Concat and a GatherElements of every
    # entry took three times as long in onnxruntime at 10x class IV).
    entries, updates = [defect_index], [stuck]
    if rows.size:
        product = g.product(layout, error, 1, compiled.n_defects, "C", "C")
        product = g.op("Reshape", product, g.shape(rows.size), name="C_e")
        base = g.op("GatherElements", frame, g.const("row_entries", rows.astype(np.int32)), axis=0,
                    name="frame_at_rows")
        corrected = g.op("Add", base, product, name="corrected_rows")
        entries.insert(0, rows)
        updates.insert(0, g.op("Clip", corrected, lower, upper, name="corrected_rows_clamped"))
    clamped_frame = g.op("Clip", frame, lower, upper, name="frame_clamped")
    scattered = g.op("Concat", *updates, axis=0, name="updates") if len(updates) > 1 else updates[0]
    clamped = g.op("ScatterElements", clamped_frame,
                   g.const("panel_entries", np.concatenate(entries).astype(np.int32)), scattered, axis=0,
                   name="compiled_flat")
    output = "next_panel" if iterations == 0 else "compiled_panel"
    g.op("Reshape", clamped, g.shape(H, W, 3), output=output)
    metadata = {
        "model": "compiled", "hops": compiled.hops, "iterations": int(iterations),
        "relaxation": compiled.relaxation, "weights": compiled.weights,
        "tolerance": compiled.tolerance, "compiled_nnz": compiled.nnz,
        "operator_fingerprint": compiled.operator_fingerprint,
        "panel_shape": json.dumps([int(H), int(W), 3]),
        **(metadata or {}),
    }
    doc = (f"defectfix: compiled correction C_{compiled.hops} of a {W} x {H} panel with "
           f"{compiled.n_defects} fixed sub-pixels, then {iterations} clipped SART iteration(s).")
    outputs = [float_tensor(output, (H, W, 3))]
    if iterations:
        g.op("Identity", "frame", output="frame_out")
        outputs.append(float_tensor("frame_out", (H, W, 3)))
    model = g.model("defectfix_compiled", [float_tensor("frame", (H, W, 3))], outputs, opset=opset, doc=doc,
                    metadata=metadata)
    if not iterations:
        return model

    from onnx import compose

    _, matrix = compiled._operator_for(projection)  # checks it is the compiled-for P
    # The SART model only needs M = rows of P (a stacked P included): its retina as (M, 1).
    sart = sart_model(matrix, panel_shape=(H, W), retina_shape=(int(matrix.shape[0]), 1), fixed_mask=compiled.fixed_mask,
                      fixed_values=compiled.fixed_values, iterations=int(iterations),
                      relaxation=compiled.relaxation, weights=compiled.weights, target="panel",
                      opset=opset, growth=growth)
    # The SART graph's own names get a prefix (its inputs and output keep theirs).
    sart = compose.add_prefix(sart, "sart_", rename_inputs=False, rename_outputs=False)
    del model.metadata_props[:], sart.metadata_props[:]  # merge_models refuses differing ones: set below
    merged = compose.merge_models(model, sart, io_map=[("compiled_panel", "panel"), ("frame_out", "target")],
                                  outputs=["next_panel"], doc_string=doc)
    del merged.metadata_props[:]
    for key, value in metadata.items():
        entry = merged.metadata_props.add()
        entry.key, entry.value = f"defectfix.{key}", str(value)
    return merged



def write_compiled_models(projection, defects, out_dir, *, hops: int = 30, iterations: int = MAX_ITERATIONS,
                          relaxation: float = 1.0, weights: str = "full", opset: int | None = None,
                          metadata: dict | None = None, external_data_threshold_bytes: int | None = None,
                          **options) -> tuple[dict, dict]:
    """A runtime bundle's compiled correction: ``compiled.npz`` and ``compiled.onnx`` in ``out_dir``.

    Parameters
    ----------
    projection : Projection
        The bundle's P (one pupil).
    defects : DefectMap
    out_dir : path
    hops : int
        K of the compiled operator.
    iterations : int
        Clipped SART iterations the model runs after the compiled step (0 to
        :data:`MAX_ITERATIONS`).
    relaxation, weights : SART's, as for the bundle's ``sart.onnx``.
    opset, metadata, external_data_threshold_bytes
        As :func:`defectfix.deploy.onnx_graph.sart_model` and ``save_model``.
    **options
        More options of :func:`defectfix.compiled.compile_correction` (``tolerance``, ``radius``).

    Returns
    -------
    paths : dict
        name -> Path of every file written.
    entry : dict
        The ``models.compiled`` entry of the bundle's ``uniforms.json``.

    Raises
    ------
    CompiledCorrectionError
        Bad options (checked before anything is compiled).
    """
    from pathlib import Path

    from ..deploy.onnx_graph import EXTERNAL_DATA_THRESHOLD_BYTES, save_model
    from .compile import check_options, compile_correction

    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) \
            or not 0 <= iterations <= MAX_ITERATIONS:
        raise CompiledCorrectionError(f"iterations must be an integer in [0, {MAX_ITERATIONS}], got {iterations!r}")
    check_options(hops=hops, relaxation=relaxation, weights=weights, **options)
    out = Path(out_dir)
    compiled = compile_correction(projection, defects, hops=hops, relaxation=relaxation, weights=weights,
                                  **options)
    paths = {"compiled.npz": compiled.save(out / "compiled.npz")}
    model = compiled_model(compiled, iterations=int(iterations), opset=opset, metadata=metadata)
    threshold = EXTERNAL_DATA_THRESHOLD_BYTES if external_data_threshold_bytes is None else external_data_threshold_bytes
    paths.update({p.name: p for p in save_model(model, out / "compiled.onnx",
                                                 external_data_threshold_bytes=threshold)})
    H, W = compiled.panel_shape
    entry = {"file": "compiled.onnx", "operator": "compiled.npz", "hops": compiled.hops,
             "iterations": int(iterations), "relaxation": compiled.relaxation, "weights": compiled.weights,
             "tolerance": compiled.tolerance, "radius": compiled.radius, "nnz": compiled.nnz,
             "nbytes": compiled.nbytes, "inputs": {"frame": [H, W, 3]}, "outputs": {"next_panel": [H, W, 3]},
             "frame": "the resampled frame m0 (no warm start: the compiled step stands for the iterations)"}
    return paths, entry
