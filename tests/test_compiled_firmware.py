"""The firmware table (.dfc) and its C reference decoder against independent oracles.

Oracles: the byte layout as docs/firmware-format.md gives it, read and written here with
``struct`` and ``zstandard`` (not through defectfix.compiled.firmware); ``zlib.crc32``; the
exact (float64) product of the dequantized entries; the dense SART transcription of
test_compiled.py for the error bound. The C decoder (``dfc.c``) must equal the Python
fixed-point apply bit for bit and the float apply to 1e-6, and refuse every damaged file.
"""

import hashlib
import struct
import zlib

import numpy as np
import pytest
import zstandard
from hypothesis import given, settings
from hypothesis import strategies as st

from defectfix.compiled import CompiledCorrection, CompiledCorrectionError, compile_correction, compile_panel
from defectfix.compiled import firmware
from defectfix.compiled.reference import ReferenceDecoder, unavailable_reason
from defectfix.defects import DefectMap
from defectfix.projection import build_projection
from test_compiled import dense_sart, random_problem, v_norm

needs_decoder = pytest.mark.skipif(unavailable_reason() is not None, reason=str(unavailable_reason()))

# docs/firmware-format.md: the header, then 9 (stored, raw) u32 pairs, the streams, the CRC-32.
HEADER = struct.Struct("<8sHHIIIIIIIBBHI16s16s16s")
STREAMS = ("defect_gaps", "stuck_codes", "counts", "positions", "values", "mantissas", "exponents",
           "column_bounds", "metadata")
FIELDS = ("magic", "version", "header_bytes", "file_bytes", "width", "height", "defects", "entries", "blocks",
          "block", "bits", "coder", "reserved", "hops", "geometry", "pupils", "operator")


def parse(data: bytes):
    """(header dict, raw streams) of a table, from the specification alone."""
    header = dict(zip(FIELDS, HEADER.unpack_from(data)))
    sizes = struct.unpack_from("<18I", data, HEADER.size)
    streams, offset = {}, HEADER.size + 72
    for k, name in enumerate(STREAMS):
        streams[name] = zstandard.ZstdDecompressor().decompress(data[offset:offset + sizes[2 * k]],
                                                                 max_output_size=sizes[2 * k + 1])
        offset += sizes[2 * k]
    return header, streams


def pack(header: dict, streams: dict) -> bytes:
    """A table from header fields and raw streams, from the specification alone (sizes and CRC filled in)."""
    stored = [zstandard.ZstdCompressor().compress(streams[name]) for name in STREAMS]
    table = struct.pack("<18I", *(n for s, name in zip(stored, STREAMS) for n in (len(s), len(streams[name]))))
    header = dict(header, file_bytes=HEADER.size + len(table) + sum(map(len, stored)) + 4)
    body = HEADER.pack(*(header[f] for f in FIELDS)) + table + b"".join(stored)
    return body + struct.pack("<I", zlib.crc32(body))


def varints(values) -> bytes:
    out = bytearray()
    for v in values:
        while True:
            out.append((v & 0x7F) | (0x80 if v > 0x7F else 0))
            v >>= 7
            if not v:
                break
    return bytes(out)


@pytest.fixture(scope="module")
def panel(small_geometry):
    defects = DefectMap.simulate(160, 90, density_multiplier=30, seed=1)
    compiled, projection = compile_panel(small_geometry, defects, hops=10, retina_shape=(30, 50))
    return compiled, projection, defects


@pytest.fixture(scope="module")
def table_file(panel, tmp_path_factory):
    return panel[0].save(tmp_path_factory.mktemp("dfc") / "panel.dfc")


@pytest.fixture(scope="module")
def table_bytes(table_file):
    return table_file.read_bytes()


def frames(shape, seed):
    """Random frames in [0, 1], the extremes 0 and 1, and one of codes that round to a half."""
    rng = np.random.default_rng(seed)
    H, W = shape
    yield rng.random((H, W, 3)).astype(np.float32)
    yield np.zeros((H, W, 3), np.float32)
    yield np.ones((H, W, 3), np.float32)
    yield (rng.integers(0, 2, (H, W, 3)) * rng.random((H, W, 3))).astype(np.float32)


# ---------------------------------------------------------------------------- layout

def test_header_and_streams_follow_the_specification(panel, table_file, table_bytes, small_geometry):
    compiled, projection, _ = panel
    header, streams = parse(table_bytes)
    assert header["magic"] == b"\x89DFC\r\n\x1a\n" and header["version"] == 1 and header["coder"] == 1
    assert header["header_bytes"] == HEADER.size + 72 == 168 and header["file_bytes"] == len(table_bytes)
    assert (header["width"], header["height"], header["defects"], header["hops"]) == (160, 90, compiled.n_defects, 10)
    assert (header["bits"], header["block"]) == (firmware.DEFAULT_BITS, firmware.DEFAULT_BLOCK)
    assert struct.unpack("<I", table_bytes[-4:])[0] == zlib.crc32(table_bytes[:-4])
    assert header["operator"].hex() == compiled.operator_fingerprint
    assert header["geometry"] == hashlib.sha256(small_geometry.key().encode()).digest()[:16]
    assert header["pupils"] != bytes(16)
    # the streams decode, by the specification, to the operator that CompiledCorrection.load returns
    L = compiled.n_defects
    index = np.cumsum(np.array(varints_decoded(streams["defect_gaps"]), np.int64) + 1) - 1
    np.testing.assert_array_equal(index, compiled.defect_index)
    counts = varints_decoded(streams["counts"])
    assert len(counts) == L and sum(counts) == header["entries"]
    q = np.frombuffer(streams["values"], np.int8).astype(np.int64)
    mantissa = np.frombuffer(streams["mantissas"], "<u2").astype(np.int64)
    exponent = np.frombuffer(streams["exponents"], np.uint8).astype(np.int64)
    gaps = varints_decoded(streams["positions"])
    dense = np.zeros((90 * 160 * 3, L))
    entry, block = 0, -1
    for j in range(L):
        pixel = 0
        for k in range(counts[j]):
            g = gaps[entry]
            pixel = index[j] // 3 + ((g >> 1) ^ -(g & 1)) if k == 0 else pixel + g + 1
            if k == 0 or (header["block"] and k % header["block"] == 0):
                block += 1
            dense[3 * pixel + index[j] % 3, j] = q[entry] * mantissa[block] * 2.0 ** -exponent[block]
            entry += 1
    assert block + 1 == header["blocks"] == mantissa.size
    table = CompiledCorrection.load(table_file)
    ours = np.zeros_like(dense)
    ours[table.rows] = table.matrix.toarray()
    np.testing.assert_array_equal(ours, dense.astype(np.float32))


def varints_decoded(data: bytes) -> list:
    out, value, shift = [], 0, 0
    for b in data:
        value |= (b & 0x7F) << shift
        shift += 7
        if b < 0x80:
            out.append(value)
            value, shift = 0, 0
    return out


# ---------------------------------------------------------------------------- quantization

@pytest.mark.parametrize("bits, block", [(4, 0), (8, 0), (8, 7), (12, 1), (16, 32)])
def test_every_entry_is_within_half_a_step_of_its_column(panel, tmp_path, bits, block):
    compiled = panel[0]
    loaded = CompiledCorrection.load(compiled.save(tmp_path / "t.dfc", bits=bits, block=block))
    H, W = compiled.panel_shape
    full, quantized = np.zeros((H * W * 3, compiled.n_defects)), np.zeros((H * W * 3, compiled.n_defects))
    full[compiled.rows] = compiled.matrix.toarray()
    quantized[loaded.rows] = loaded.matrix.toarray()
    qmax = 2 ** (bits - 1) - 1
    step = np.abs(full).max(axis=0) / qmax * (1 + 2.0 ** -15)  # a block's step is at most its column's
    error = np.abs(quantized - full)
    assert np.all(error <= 0.5 * step[None, :] * (1 + 1e-6) + np.abs(full) * 2.0 ** -23)  # + float32 rounding
    assert np.all(quantized[full == 0] == 0)  # nothing appears where C has no entry


def test_quantized_error_stays_within_the_grown_bound(small_geometry, tmp_path):
    projection = build_projection(small_geometry, retina_shape=(30, 50))
    defects = DefectMap.simulate(160, 90, density_multiplier=30, seed=4)
    compiled = compile_correction(projection, defects, hops=8)
    m0 = np.random.default_rng(5).random((90, 160, 3)).astype(np.float32)
    exact = dense_sart(projection.matrix, m0, defects.fixed_mask, defects.fixed_values, 8)
    for bits in (3, 6):
        loaded = CompiledCorrection.load(compiled.save(tmp_path / "b.dfc", bits=bits, block=0))
        error = v_norm(projection.matrix, loaded.apply(m0, clip=False) - exact)
        assert 0 < error <= loaded.error_bound(m0)
        assert loaded.error_bound(m0) >= compiled.error_bound(m0)
    # Saved again without P (a loaded operator), the bound is unknown: inf, not a false number.
    again = CompiledCorrection.load(loaded.save(tmp_path / "again.dfc"))
    assert np.isinf(again.error_bound(m0))


def test_quantization_costs_little_psnr_and_shrinks_the_file(panel, tmp_path):
    from defectfix.metrics import psnr

    compiled, projection, _ = panel
    m0 = next(frames((90, 160), 0))
    reference = projection.retina_image(m0)
    exact = psnr(reference, projection.retina_image(compiled.apply(m0)))
    table = CompiledCorrection.load(compiled.save(tmp_path / "d.dfc"))
    npz = compiled.save(tmp_path / "d.npz", format="npz")
    assert (tmp_path / "d.dfc").stat().st_size < npz.stat().st_size / 5
    assert abs(psnr(reference, projection.retina_image(table.apply(m0))) - exact) < 0.05


def test_fixed_point_apply_is_the_rounded_exact_product(panel, table_bytes):
    table = firmware.decode(table_bytes)
    H, W = table.panel_shape
    for frame in frames((H, W), 1):
        codes = firmware.frame_codes(frame)
        m = codes.reshape(-1).astype(np.float64)
        e = table.stuck_codes.astype(np.float64) - m[table.defect_index]
        value = table.q * table.mantissa[table.entry_block] * np.exp2(-table.exponent[table.entry_block].astype(float))
        exact = m.copy()
        np.add.at(exact, table.entry_row, value * e[table.entry_column])
        exact = np.clip(exact, 0, 65535)
        exact[table.defect_index] = table.stuck_codes
        out = table.apply_fixed(codes).reshape(-1).astype(np.float64)
        assert np.abs(out - exact).max() <= 0.5 + 1e-3  # rounding to a code, and 2^-17 per term


# ---------------------------------------------------------------------------- the C decoder

@needs_decoder
def test_c_decoder_matches_the_python_apply(panel, table_file, table_bytes):
    compiled = panel[0]
    table = firmware.decode(table_bytes)
    loaded = CompiledCorrection.load(table_file)
    for source in (table_file, table_bytes):  # a file the C code reads, and bytes
        decoder = ReferenceDecoder(source)
        info = decoder.info
        assert (info["width"], info["height"], info["n_defects"], info["nnz"]) == (160, 90, compiled.n_defects, table.q.size)
        assert info["n_rows"] == loaded.rows.size and info["operator_digest"].hex() == compiled.operator_fingerprint
        for frame in frames((90, 160), 2):
            codes = firmware.frame_codes(frame)
            fixed = decoder.apply_fixed(codes)
            np.testing.assert_array_equal(fixed, table.apply_fixed(codes))  # bit for bit
            values = codes / np.float32(65535)
            floats = decoder.apply_float(values)
            np.testing.assert_allclose(floats, loaded.apply(values), atol=1e-6, rtol=0)
            assert np.abs(fixed / 65535.0 - floats).max() <= 1 / 65535 + 1e-6  # fixed vs float: 1 code


@needs_decoder
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10 ** 6), bits=st.sampled_from([4, 5, 8, 9, 16]), block=st.integers(0, 5))
def test_c_decoder_matches_on_random_problems(seed, bits, block):
    P, mask, values, m0 = random_problem(seed, H=9, W=11, M=60)
    compiled = compile_correction(P, (mask, values), hops=4, tolerance=0.0, radius=None,
                                  retina_shape=(60, 1))
    data = firmware.encode(compiled, bits=bits, block=block, metadata=compiled._metadata())
    table = firmware.decode(data)
    decoder = ReferenceDecoder(data)
    for frame in frames((9, 11), seed):
        codes = firmware.frame_codes(frame)
        np.testing.assert_array_equal(decoder.apply_fixed(codes), table.apply_fixed(codes))


def damaged_tables(good: bytes):
    """(name, bytes, message) of files every decoder must refuse, built by the specification."""
    header, streams = parse(good)
    L = header["defects"]
    index = np.cumsum(np.array(varints_decoded(streams["defect_gaps"])) + 1) - 1
    counts = varints_decoded(streams["counts"])
    first = int(np.flatnonzero(counts)[0])
    gaps = varints_decoded(streams["positions"])
    start = int(sum(counts[:first]))
    on_defect = list(gaps)
    on_defect[start] = 0  # zigzag 0: the column's first entry on its own defect
    off_panel = list(gaps)
    off_panel[start] = 2 * 160 * 90 * 2  # far beyond the last pixel
    values = bytearray(streams["values"])
    values[0] = 0x80  # -128: outside the 8-bit range +-127
    exponents = bytearray(streams["exponents"])
    exponents[0] = 63
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0x01
    foreign = b"\x89PNG\r\n\x1a\n" + good[8:]
    return [
        ("empty", b"", "signature"),
        ("foreign", foreign, "signature"),
        ("header only", good[:100], "truncated"),
        ("truncated", good[:-1], "truncated"),
        ("padded", good + b"\0", "padded"),
        ("flipped bit", bytes(flipped), "checksum"),
        ("newer version", pack(dict(header, version=2), streams), "version"),
        ("another coder", pack(dict(header, coder=2), streams), "coder"),
        ("one entry more", pack(dict(header, entries=header["entries"] + 1), streams), "values"),
        ("one block more", pack(dict(header, blocks=header["blocks"] + 1), streams), "stream|blocks"),
        ("short stuck codes", pack(header, dict(streams, stuck_codes=streams["stuck_codes"][:-2])), "stuck_codes"),
        ("defect off the panel", pack(header, dict(streams, defect_gaps=varints([160 * 90 * 3] + [0] * (L - 1)))),
         "outside"),
        ("entry on its defect", pack(header, dict(streams, positions=varints(on_defect))), "defective"),
        ("entry off the panel", pack(header, dict(streams, positions=varints(off_panel))), "outside"),
        ("value out of range", pack(header, dict(streams, values=bytes(values))), "range"),
        ("scale out of range", pack(header, dict(streams, exponents=bytes(exponents))), "scale"),
        ("varint too long", pack(header, dict(streams, counts=b"\xff" * 10 + streams["counts"])), "counts"),
        ("damaged stream", _damaged_stream(good), "damaged"),
    ]


def _damaged_stream(good: bytes) -> bytes:
    """The positions stream's compressed bytes garbled, the CRC made right again."""
    sizes = struct.unpack_from("<18I", good, HEADER.size)
    offset = HEADER.size + 72 + sum(sizes[0:6:2])
    data = bytearray(good)
    data[offset + 4:offset + 12] = b"\x00\xff" * 4  # past zstd's magic number: the frame itself
    return bytes(data[:-4]) + struct.pack("<I", zlib.crc32(bytes(data[:-4])))


@pytest.mark.parametrize("case", range(18))
def test_damaged_tables_are_refused_with_a_reason(table_bytes, case, tmp_path):
    name, data, message = damaged_tables(table_bytes)[case]
    path = tmp_path / "bad.dfc"
    path.write_bytes(data)
    with pytest.raises(CompiledCorrectionError, match=message):
        if name in ("empty", "foreign"):
            firmware.decode(data)
        else:
            CompiledCorrection.load(path)
    if unavailable_reason() is None:
        with pytest.raises(CompiledCorrectionError, match=message):
            ReferenceDecoder(path)


def test_a_foreign_file_is_refused_by_load(tmp_path):
    path = tmp_path / "photo.dfc"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))
    with pytest.raises(CompiledCorrectionError, match="not a readable compiled correction"):
        CompiledCorrection.load(path)


def test_bad_save_options_are_refused_before_writing(panel, tmp_path):
    compiled = panel[0]
    for options, message in (({"bits": 1}, "bits"), ({"bits": 17}, "bits"), ({"block": -1}, "block"),
                             ({"format": "npz", "bits": 8}, "npz"), ({"format": "zip"}, "format")):
        with pytest.raises(CompiledCorrectionError, match=message):
            compiled.save(tmp_path / "x.dfc", **options)
        assert not (tmp_path / "x.dfc").exists()


@pytest.fixture(scope="module")
def dfc_apply(tmp_path_factory):
    """The command-line reference (dfc_apply.c + dfc.c) built with the machine's C compiler."""
    import shutil
    import subprocess
    import sysconfig
    from pathlib import Path

    compiler = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(compiler) is None or unavailable_reason() is not None:
        pytest.skip(f"no C compiler ({compiler}) or no libzstd headers: {unavailable_reason()}")
    source = Path(firmware.__file__).parent / "_decoder"
    exe = tmp_path_factory.mktemp("cli") / "dfc-apply"
    subprocess.run([compiler, "-std=c99", "-O2", str(source / "dfc_apply.c"), str(source / "dfc.c"), "-lzstd", "-lm",
                    "-o", str(exe)], check=True, capture_output=True)
    return exe


def test_command_line_decoder_applies_a_raw_frame(dfc_apply, table_file, table_bytes, tmp_path):
    import subprocess

    table = firmware.decode(table_bytes)
    codes = firmware.frame_codes(next(frames((90, 160), 7)))
    (tmp_path / "frame.raw").write_bytes(codes.astype("<u2").tobytes())
    subprocess.run([str(dfc_apply), str(table_file), str(tmp_path / "frame.raw"), str(tmp_path / "out.raw")],
                   check=True)
    out = np.frombuffer((tmp_path / "out.raw").read_bytes(), "<u2").reshape(90, 160, 3)
    np.testing.assert_array_equal(out, table.apply_fixed(codes))
    # bad input: one line on stderr, exit code 2, no output written
    (tmp_path / "short.raw").write_bytes(b"\0" * 10)
    for args in ([str(tmp_path / "frame.raw"), str(tmp_path / "frame.raw")],  # a frame is not a table
                 [str(table_file), str(tmp_path / "short.raw")]):
        proc = subprocess.run([str(dfc_apply), *args, str(tmp_path / "bad.raw")], capture_output=True, text=True)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert not (tmp_path / "bad.raw").exists()


def test_bench_tradeoff_rows_describe_the_tables(panel):
    from defectfix.bench.compiled import _firmware_markdown, _firmware_tradeoff

    compiled, projection, _ = panel
    views = {"noise": next(frames((90, 160), 8))}
    rows = _firmware_tradeoff((projection, compiled, "small", 1), views, {"bits": (4, 16), "blocks": (0,)}, 1)
    by = {(r["bits"], r["block"]): r for r in rows}
    assert set(by) == {(4, 0), (16, 0), (firmware.DEFAULT_BITS, firmware.DEFAULT_BLOCK)}
    for (bits, block), row in by.items():
        data = firmware.encode(compiled, bits=bits, block=block, metadata=compiled._metadata())
        assert row["file_bytes"] == len(data) and row["entries"] == firmware.decode(data).q.size
    # fewer bits: a smaller file that loses more; 16 bits loses nothing measurable
    assert by[(4, 0)]["file_bytes"] < by[(16, 0)]["file_bytes"]
    assert by[(4, 0)]["psnr_loss_db_0"] > by[(16, 0)]["psnr_loss_db_0"] and abs(by[(16, 0)]["psnr_loss_db_0"]) < 1e-3
    assert "### Targets (default table)" in _firmware_markdown(rows, quick=True)
