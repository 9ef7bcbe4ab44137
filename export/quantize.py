"""8-bit copies of exported models: dynamic int8 quantisation of the weight matrices.

onnxruntime's ``quantize_dynamic`` turns each Gemm/MatMul with constant weights into
``DynamicQuantizeLinear`` + ``MatMulInteger``: weights stored as int8 in 7 bits (per output
channel; `quantize_model` says why), activations quantised per batch at run time. The
distance matrices of the ball query and kNN have no constant operand, so they stay float32
and neighbour choice is unchanged. The network ran 1.3-1.6x as fast on AVX-512 VNNI cores,
1.14-1.25x on AVX2 ones; what that costs in quality is measured by bench/upsampling.py
(docs/benchmarks.md).
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

# Metadata keys onnxruntime's quantiser adds that are not puup's (and not JSON).
FOREIGN_METADATA_KEYS = ("onnx.infer",)
# Largest |int8 - fp32| output difference accepted on random unit-sphere patches (patch
# radius 1): beyond this the quantised net is not a copy of the original. Measured here
# 0.005-0.01, a tenth of the output point spacing of a 256 -> 1024 patch (~0.06).
INT8_TOLERANCE = 0.05
# Patches compared between the int8 copy and the original.
COMPARE_PATCHES = 8


class QuantReport(NamedTuple):
    """Output difference of the int8 copy from the fp32 original on random patches."""

    max_abs_diff: float
    mean_abs_diff: float
    tolerance: float


def quantize_model(src: str | Path, dst: str | Path, *, tolerance: float = INT8_TOLERANCE) -> QuantReport:
    """Write an int8 copy of the fp32 puup model ``src`` to ``dst``.

    The metadata is kept, with ``"precision": "int8"``; every node must stay in the
    default ONNX domain, and the copy must match ``src`` within ``tolerance`` on random
    patches. Written through a temporary file: on failure nothing is left at ``dst``.
    """
    import onnx
    import onnxruntime as ort
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from export.onnx_export import check_default_domain, feed, publish_file, random_unit_patches, sample_rows

    src, dst = Path(src), Path(dst)
    original = onnx.load(str(src))
    meta = {p.key: p.value for p in original.metadata_props}
    if json.loads(meta.get("precision", '"fp32"')) != "fp32":
        raise ValueError(f"{src} is not an fp32 puup model (precision {meta.get('precision')}); quantise the original")
    # onnxruntime's per-channel int8 MatMul takes 2-D weights only: the branch-batched
    # expansion weights (r, 256, 128) stay float32 (about 5% of the multiply-adds)
    dims = {t.name: len(t.dims) for t in original.graph.initializer}
    keep_float = [n.name for n in original.graph.node if n.op_type in ("MatMul", "Gemm") and dims.get(n.input[1], 2) != 2]
    fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".tmp.onnx")
    os.close(fd)
    try:
        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)  # its "consider pre-processing" advice is for image models' shape inference
        try:
            # weights in 7 bits (reduce_range): onnxruntime multiplies uint8 activations by int8 weights with
            # AVX2's vpmaddubsw on CPUs without VNNI (AMD EPYC here), whose pairwise int16 sums saturate with
            # 8-bit weights: the bundled model's copy was 6.6x further from fp32 there (mean 0.0042 against
            # 0.00064 with uint8 weights) and a random one failed the tolerance (0.118); with 7 bits, 0.00085
            # and 0.026. VNNI and AMX CPUs sum in int32 and never saturated; the same kernels run either way
            quantize_dynamic(str(src), tmp, weight_type=QuantType.QInt8, per_channel=True, reduce_range=True,
                             nodes_to_exclude=keep_float)
        finally:
            root.setLevel(level)
        proto = onnx.load(tmp)
        kept = [p for p in proto.metadata_props if p.key not in FOREIGN_METADATA_KEYS and p.key != "precision"]
        del proto.metadata_props[:]
        proto.metadata_props.extend(kept)
        entry = proto.metadata_props.add()
        entry.key, entry.value = "precision", json.dumps("int8")
        onnx.save(proto, tmp)
        check_default_domain(tmp)
        sessions = [ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for p in (src, tmp)]
        x = random_unit_patches(COMPARE_PATCHES, json.loads(meta["patch_size"]), seed=0)
        diffs = []
        for rows in (None, sample_rows(len(x), len(x[0]), seed=0)):  # every row, and some (a file with the row input)
            want, got = (s.run(None, feed(s, x, rows))[0] for s in sessions)
            diffs.append(np.abs(got - want).ravel())
        diff = np.concatenate(diffs)
        report = QuantReport(float(diff.max()), float(diff.mean()), tolerance)
        if not report.max_abs_diff <= tolerance:
            raise ValueError(f"the int8 copy differs from {src} by {report.max_abs_diff:.3g} > tolerance {tolerance:g}")
        publish_file(tmp, dst)
        return report
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def describe(report: QuantReport, path: str | Path) -> str:
    """The one-line summary both command lines print after writing an int8 copy."""
    return (f"Wrote {path} (int8 vs fp32 max |diff| {report.max_abs_diff:.2g}, "
            f"mean {report.mean_abs_diff:.2g} <= {report.tolerance:g})")


def main() -> None:
    from puup.model import int8_model_path

    import argparse

    parser = argparse.ArgumentParser(prog="python -m export.quantize", description="Write an int8 copy of a puup ONNX model.")
    parser.add_argument("model", help="an fp32 model written by python -m export or puup train")
    parser.add_argument("-o", "--output", default=None, help="where to write it [default: MODEL_int8.onnx beside it]")
    args = parser.parse_args()
    out = Path(args.output) if args.output else int8_model_path(args.model)
    print(describe(quantize_model(args.model, out), out))


if __name__ == "__main__":
    main()
