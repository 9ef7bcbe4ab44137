"""python -m export CHECKPOINT -o MODEL.onnx [--int8]: export a training checkpoint to ONNX."""

from __future__ import annotations

import argparse
import sys

from export.onnx_export import export_onnx, load_checkpoint_model
from export.quantize import describe, quantize_model
from puup.errors import InputError
from puup.model import int8_model_path


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m export", description=__doc__)
    parser.add_argument("checkpoint", help="a checkpoint written by puup train (runs/NAME/*.pt)")
    parser.add_argument("-o", "--output", required=True, help="where to write the .onnx file")
    parser.add_argument("--int8", action="store_true", help="also write an 8-bit copy beside it (NAME_int8.onnx)")
    args = parser.parse_args()
    try:
        model, ckpt = load_checkpoint_model(args.checkpoint)
    except InputError as exc:  # a file that is not a checkpoint: one line, exit 2 as in `puup`
        print(f"Error: {exc}", file=sys.stderr)
        sys.exit(2)
    report = export_onnx(model, args.output, provenance=ckpt.get("provenance"), metrics=ckpt.get("metrics"))
    print(f"Wrote {args.output} (onnxruntime vs torch max |diff| {report.max_abs_diff:.2g} <= {report.tolerance:g})")
    if args.int8:
        small = int8_model_path(args.output)
        print(describe(quantize_model(args.output, small), small))


if __name__ == "__main__":
    main()
