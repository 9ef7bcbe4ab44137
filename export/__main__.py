"""python -m export CHECKPOINT -o MODEL.onnx [--int8]: export a training checkpoint to ONNX.

python -m export --from-onnx OLD.onnx -o NEW.onnx [--int8]: re-export a puup model file's
weights with the current exporter (its training and metrics metadata are kept).
"""

from __future__ import annotations

import argparse
import sys

from export.onnx_export import export_onnx, load_checkpoint_model, load_onnx_model
from export.quantize import describe, quantize_model
from puup.errors import InputError
from puup.model import int8_model_path


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m export", description=__doc__)
    parser.add_argument("checkpoint", help="a checkpoint written by puup train (runs/NAME/*.pt), or with "
                        "--from-onnx a puup model file")
    parser.add_argument("--from-onnx", action="store_true", help="CHECKPOINT is an fp32 puup model file: re-export "
                        "its weights and metadata with this exporter")
    parser.add_argument("-o", "--output", required=True, help="where to write the .onnx file")
    parser.add_argument("--int8", action="store_true", help="also write an 8-bit copy beside it (NAME_int8.onnx)")
    args = parser.parse_args()
    try:
        if args.from_onnx:
            model, meta = load_onnx_model(args.checkpoint)
            provenance, metrics = meta.get("training"), meta.get("metrics")
        else:
            model, ckpt = load_checkpoint_model(args.checkpoint)
            provenance, metrics = ckpt.get("provenance"), ckpt.get("metrics")
    except (InputError, OSError) as exc:  # not a checkpoint / model file: one line, exit 2 as in `puup`
        print(f"Error: {exc}", file=sys.stderr)
        sys.exit(2)
    report = export_onnx(model, args.output, provenance=provenance, metrics=metrics)
    print(f"Wrote {args.output} (onnxruntime vs torch max |diff| {report.max_abs_diff:.2g} <= {report.tolerance:g})")
    if args.int8:
        small = int8_model_path(args.output)
        print(describe(quantize_model(args.output, small), small))


if __name__ == "__main__":
    main()
