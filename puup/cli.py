"""The `puup` command line: each command parses its options, makes one call into the
Python API (puup.api) and prints; no work is done here.

stdout carries results only (written paths, or JSON with --json); logs and progress go to
stderr. Bad values or files exit 2 with ``Error: ...``; runtime failures exit 1. Every
message is printed as plain text (file contents, paths and hints may hold ``[...]``).
"""

from __future__ import annotations

import json
import re
import sys
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

from puup import defaults
from puup.errors import InputError

try:  # typer >= 0.16 carries its own copy of click; its exceptions are the ones raised
    from typer._click import exceptions as click_errors
except ImportError:  # pragma: no cover - older typer on the real click
    from click import exceptions as click_errors

# Flags of the library's parameters where the flag is not simply --name-with-dashes.
FLAG_OF_PARAM = {"output": "-o", "points": "INPUT", "n_disks": "--disks", "check_memory=False": "--no-memory-check",
                 "noisy_model=None": "--noisy-model none"}


def flag_of(param: str) -> str:
    """The command-line spelling of a library parameter: ``trim_quantile`` -> ``--trim-quantile``."""
    return FLAG_OF_PARAM.get(param, "--" + param.replace("_", "-"))


class _OneLineErrors(typer.core.TyperGroup):
    """Usage errors (a value that does not parse, a number out of range, an unknown
    option) as one ``Error:`` line and exit 2, instead of click's usage box."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except click_errors.NoArgsIsHelpError as exc:  # `puup upsample` alone: its help, as typer shows it
            typer.rich_utils.rich_format_help(obj=exc.ctx.command, ctx=exc.ctx, markup_mode="rich")
            sys.exit(2)
        except click_errors.UsageError as exc:
            where = exc.ctx.command_path if exc.ctx is not None else "puup"
            message = exc.format_message()
            given = _given_value(exc, args[0] if args else kwargs.get("args"))
            if given is not None and repr(given) not in message:
                message += f", got {given!r}"
            err_console.print(f"[red]Error:[/red] {escape(message)} (see {escape(where)} --help)", soft_wrap=True)
            sys.exit(2)
        except click_errors.ClickException as exc:
            err_console.print(f"[red]Error:[/red] {escape(exc.format_message())}", soft_wrap=True)
            sys.exit(exc.exit_code)
        except typer.Abort:
            err_console.print("Aborted.")
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


def _given_value(exc: Exception, argv) -> str | None:
    """The text given to the option a BadParameter is about (click's message leaves it out:
    ``--rate abc`` says only that the input should be a number), from the command line."""
    param = getattr(exc, "param", None)
    if not isinstance(exc, click_errors.BadParameter) or param is None:
        return None
    tokens = list(sys.argv[1:] if argv is None else argv)
    names = set(getattr(param, "opts", ())) | set(getattr(param, "secondary_opts", ()))
    for i, token in enumerate(tokens):
        name, eq, value = token.partition("=")
        if name in names:
            return value if eq else (tokens[i + 1] if i + 1 < len(tokens) else None)
    return None


app = typer.Typer(
    name="puup",
    help="Make sparse, uneven point clouds dense and uniform with PU-Net (CPU, onnxruntime).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=_OneLineErrors,
)

err_console = Console(stderr=True, highlight=False)


@contextmanager
def handle_errors(verbose: bool = False, *, arguments: dict[str, str] | None = None):
    """Map exceptions to the exit codes of the house style: 2 for bad input, 1 for failures.
    arguments: library parameters that this command takes as positional arguments, and how
    its usage line names them (``{"model": "MODEL"}`` for ``puup info``)."""
    arguments = arguments or {}
    try:
        yield
    except InputError as exc:
        err_console.print(f"[red]Error:[/red] {escape(exc.render(lambda p: arguments.get(p) or flag_of(p)))}", soft_wrap=True)
        raise typer.Exit(2)
    except (typer.Exit, typer.Abort, KeyboardInterrupt):
        raise
    except Exception as exc:  # noqa: BLE001 - every other failure is a one-line exit 1
        if verbose:
            traceback.print_exc(file=sys.stderr)
        msg = str(exc) or type(exc).__name__
        err_console.print(f"[red]Failed:[/red] {escape(msg)}", soft_wrap=True)
        raise typer.Exit(1)


def _start_progress(quiet: bool):
    """A started, transient progress bar on stderr (count, ETA), or None when quiet."""
    if quiet:
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    progress = Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        console=err_console, transient=True,
    )
    progress.start()
    return progress


def print_json(obj) -> None:
    """Write one JSON document to stdout."""
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")


def warn(message: str) -> None:
    """One yellow ``Warning:`` line on stderr (the message is printed as plain text)."""
    err_console.print(f"[yellow]Warning:[/yellow] {escape(message)}", soft_wrap=True)


def say(message: str) -> None:
    """One plain line on stderr."""
    err_console.print(escape(message), soft_wrap=True)


# ------------------------------------------------------------------ upsample / info
INPUT_PANEL = "Input"
MODEL_PANEL = "Model"
OUTPUT_PANEL = "Output"
CHUNK_PANEL = "Chunks (scans bigger than memory)"


@app.command(no_args_is_help=True)
def upsample(
    inputs: list[Path] = typer.Argument(..., metavar="INPUT...", help="Point cloud(s) to upsample: .ply, .xyz/.txt/.pts, .pcd or .las/.laz, or folders of them (one model session for all).", show_default=False),
    rate: Optional[float] = typer.Option(
        None, "--rate", "-r", help="Total upsampling factor, any real >= 1 \\[default: the model's rate ** iters].",
        rich_help_panel=MODEL_PANEL, show_default=False,
    ),
    iters: Optional[int] = typer.Option(
        None, "--iters", "-i", help="Passes of the model, each feeding the next \\[default: fewest reaching --rate].",
        rich_help_panel=MODEL_PANEL, show_default=False,
    ),
    model: Optional[Path] = typer.Option(
        None, "--model", "-m", help="ONNX model file \\[default: the bundled model].", rich_help_panel=MODEL_PANEL,
        show_default=False,
    ),
    noisy_model: Optional[str] = typer.Option(
        None, "--noisy-model", help="ONNX model run instead of --model on the first pass of a noisy input (as --denoise "
        "auto estimates it), on the raw input or one denoised less; none: --model for every input \\[default: the "
        "bundled noise-trained model when --model is not given, else none].", rich_help_panel=MODEL_PANEL,
        show_default=False, metavar="PATH|none",
    ),
    threads: Optional[int] = typer.Option(
        None, "--threads", "-t", min=1, help="CPU threads of the inference engine \\[default: all cores].",
        rich_help_panel=MODEL_PANEL, show_default=False,
    ),
    precision: Optional[str] = typer.Option(
        None, "--precision", help="fp32; int8: the bundled model's 8-bit copy, about 2x faster on CPU (cost in "
        "docs/benchmarks.md); or bf16: an fp32 model with its layers in bfloat16, its geometry and output layer in "
        "float32, with "
        "--engine openvino on a CPU with bfloat16 instructions (docs/usage.md) \\[default: the model file's].",
        rich_help_panel=MODEL_PANEL, show_default=False,
    ),
    device: str = typer.Option("cpu", "--device", help="cpu, or cuda (needs the onnxruntime-gpu package).", rich_help_panel=MODEL_PANEL),
    engine: str = typer.Option(
        defaults.ENGINES[0], "--engine", help="Inference engine: onnxruntime, or openvino (OpenVINO's CPU plugin, fp32 "
        f"models only, outputs within {defaults.ENGINE_TOLERANCE:g} of onnxruntime's; pip install 'puup\\[openvino]').",
        rich_help_panel=MODEL_PANEL,
    ),
    seed: int = typer.Option(defaults.SEED, "--seed", help="Seed of the FPS start points; same seed, same output.", rich_help_panel=MODEL_PANEL),
    refine: bool = typer.Option(
        True, "--refine/--no-refine", help="Refine the network's points: spread clumps apart, project onto a quadric fitted "
        "to the input's nearest points, keep them inside the input's extent (docs/usage.md); --no-refine: the network alone.",
        rich_help_panel=MODEL_PANEL,
    ),
    spread: int = typer.Option(
        defaults.SPREAD_ITERS, "--spread", min=0, help="Iterations of the spreading step of --refine; 0 = project only.",
        rich_help_panel=MODEL_PANEL,
    ),
    tiling: str = typer.Option(
        "auto", "--tiling", help=f"How each pass cuts the cloud into patches: auto (cells from {defaults.CELL_MIN_POINTS:,} "
        "points with a model that takes wide patches, as the bundled ones do; balls below), balls (patches of the model's "
        f"patch size, 256 points for the bundled ones, each point in about two), or cells (cells of up to "
        f"{defaults.CELL_POINTS:,} points, each patch its cell plus the {defaults.CELL_PATCH_POINTS - defaults.CELL_POINTS:,} "
        f"points nearest it: up to {defaults.CELL_POINTS / defaults.CELL_PATCH_POINTS:.2f} of the network's work kept).",
        rich_help_panel=MODEL_PANEL,
    ),
    denoise: str = typer.Option(
        "auto", "--denoise", help="auto: estimate the input's noise from its own local fits and, if it is noisy, move "
        "it onto wider fits and run --noisy-model on it or, without one, move it onto the clean model's fits before "
        "--model sees it; off; or a neighbour count K to always denoise with K (both: --model alone).",
        rich_help_panel=MODEL_PANEL,
    ),
    output: Optional[Path] = typer.Option(
        None, "--output", "-o", help="Output file; the extension picks the format \\[default: INPUT_x<rate> beside the input].",
        rich_help_panel=OUTPUT_PANEL, show_default=False,
    ),
    force: bool = typer.Option(False, "--force", "-f", help="Overwrite the output if it exists.", rich_help_panel=OUTPUT_PANEL),
    xyz_only: bool = typer.Option(
        False, "--xyz-only", help="Write coordinates only; by default colours, intensity and normals are carried from the nearest input point.",
        rich_help_panel=OUTPUT_PANEL,
    ),
    reconstruct: bool = typer.Option(
        False, "--reconstruct", help="Then mesh the output as `puup reconstruct` does (writes OUTPUT_mesh.ply).",
        rich_help_panel=OUTPUT_PANEL,
    ),
    memory_check: bool = typer.Option(
        True, "--memory-check/--no-memory-check", help="Before the work, refuse a rate whose memory estimate exceeds "
        "what the machine has available (the message says both); --no-memory-check starts anyway.",
        rich_help_panel=MODEL_PANEL,
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or summary on stderr.", rich_help_panel=OUTPUT_PANEL),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout instead of the path.", rich_help_panel=OUTPUT_PANEL),
    verbose: bool = typer.Option(False, "--verbose", help="Show tracebacks of failures.", rich_help_panel=OUTPUT_PANEL),
    chunk_size: Optional[float] = typer.Option(
        None, "--chunk-size", help="Upsample in chunks of this edge, in the cloud's units (metres for a georeferenced scan), "
        "each with a halo of --buffer \\[default: chunked only above puup.defaults.CHUNK_POINT_BUDGET points].",
        rich_help_panel=CHUNK_PANEL, show_default=False,
    ),
    buffer: Optional[float] = typer.Option(
        None, "--buffer", help="Halo width around each chunk, in the cloud's units \\[default: one patch radius at the cloud's density].",
        rich_help_panel=CHUNK_PANEL, show_default=False,
    ),
    workers: Optional[int] = typer.Option(
        None, "--workers", min=1, help="Run the chunks on a Dask LocalCluster of this many processes (pip install 'puup\\[dask]').",
        rich_help_panel=CHUNK_PANEL, show_default=False,
    ),
    scheduler: Optional[str] = typer.Option(
        None, "--scheduler", help="Run the chunks on the Dask cluster at this address, e.g. tcp://host:8786 (docs/usage.md).",
        rich_help_panel=CHUNK_PANEL, show_default=False,
    ),
):
    """Upsample a point cloud with PU-Net: tile, infer, merge by FPS, repeat.

    Example: puup upsample scan.ply            (x4 with the bundled model, writes scan_x4.ply)
             puup upsample scan.pcd --iters 2  (x16 in two passes)
             puup upsample big.laz --chunk-size 500 --workers 2  (in 500 m chunks on 2 processes)
             puup upsample scans/ -o dense/  (every point file of scans/, one model session)
    """
    from puup.api import Upsampler, check_upsample_output

    with handle_errors(verbose):
        files = _expand_inputs(inputs)
        if len(files) > 1 or inputs[0].is_dir():
            return _upsample_many(
                files, output, model=model, noisy_model=_parse_noisy_model(noisy_model), precision=precision, threads=threads,
                device=device, engine=engine, rate=rate, iters=iters,
                seed=seed, refine=refine, spread=spread, tiling=tiling, denoise=denoise, xyz_only=xyz_only, force=force,
                reconstruct=reconstruct, quiet=quiet, as_json=as_json, memory_check=memory_check,
                chunked=any(v is not None for v in (chunk_size, buffer, workers, scheduler)),
            )
        input = files[0]
        # Every output problem is found before the model is read; only the default name of
        # an --iters output waits for the model's rate.
        early = check_upsample_output(input, output, output_rate=rate, force=force)
        if reconstruct and early is not None:
            _check_upsample_mesh(early, force)
        denoise = _parse_denoise(denoise)
        up = Upsampler(model, precision=precision, threads=threads, device=device, engine=engine,
                       noisy_model=_parse_noisy_model(noisy_model))
        up.check_tiling(tiling)
        from puup.chunks import chunked_mode_note

        note = chunked_mode_note(input, asked=any(v is not None for v in (chunk_size, buffer, workers, scheduler)))
        if note is not None:
            return _upsample_chunked(
                input, output, up.model, note, noisy_model=up.noisy_model_path, rate=rate, iters=iters, seed=seed,
                refine=refine, spread=spread, tiling=tiling,
                denoise=denoise, threads=threads, xyz_only=xyz_only, force=force, reconstruct=reconstruct, quiet=quiet, as_json=as_json,
                chunk_size=chunk_size, buffer=buffer, workers=workers, scheduler=scheduler,
            )
        out = up.check_output(input, output, rate=rate, iters=iters, force=force)
        if reconstruct and early is None:
            _check_upsample_mesh(out, force)
        progress, task = _start_progress(quiet), None

        def on_pass(i: int, n: int, n_in: int) -> None:
            nonlocal task
            if progress is not None:
                task = progress.add_task(f"pass {i + 1}/{n}: {n_in:,} points", total=None)

        def on_batch(done: int, total: int) -> None:
            if progress is not None and task is not None:
                progress.update(task, completed=done, total=total)

        try:
            done = up.upsample_file(input, out, force=force, xyz_only=xyz_only, rate=rate, iters=iters, seed=seed,
                                    refine=refine, spread=spread, tiling=tiling, denoise=denoise, on_pass=on_pass,
                                    on_batch=on_batch, check_memory=memory_check)
        finally:
            if progress is not None:
                progress.stop()
        if done.result.dropped_nonfinite and not quiet:
            warn(f"dropped {done.result.dropped_nonfinite:,} points with non-finite coordinates")
        if not quiet and (done.result.denoise_k or done.result.noisy_model is not None):
            say(_noisy_input_message(done.result))
        if as_json:
            print_json(done.as_dict())
        else:
            sys.stdout.write(f"{done.path}\n")
        if not quiet:
            say(done.summary(up.rate) + ("" if reconstruct else f" -> puup reconstruct {done.path}"))
        if reconstruct:
            from puup.api import reconstruct as make_mesh

            mesh = make_mesh(done.path, force=force)
            if not as_json:
                sys.stdout.write(f"{mesh.path}\n")
            if not quiet:
                say(mesh.summary())


def _noisy_input_message(result) -> str:
    """The stderr line about a noisy input (`puup.api.Upsampled`): which model ran, whether the
    input was denoised first, and the flags that turn each off."""
    head = f"Noisy input (noise ratio {result.noise_ratio:.3f}): "
    if result.noisy_model is None:
        return head + f"denoised with {result.denoise_k}-neighbour fits before upsampling (--denoise off to keep it as it is)"
    return (head + f"denoised with {result.denoise_k}-neighbour fits, then upsampled with the noise-trained model "
            f"{result.noisy_model.name} (--noisy-model none: denoise it for --model instead; --denoise off: neither)")


def _parse_noisy_model(text: str | None) -> str | Path | None:
    """--noisy-model as Upsampler takes it: "auto" when not given, None for none, else a path."""
    if text is None:
        return "auto"
    return None if text.strip().lower() == "none" else Path(text)


def _parse_denoise(text: str) -> str | int:
    """--denoise as upsample_points takes it: "auto", "off" or a neighbour count."""
    if text in ("auto", "off"):
        return text
    try:
        return int(text)
    except ValueError:
        raise InputError(f"--denoise must be auto, off or a neighbour count, got {text!r}") from None


def _expand_inputs(inputs: list[Path]) -> list[Path]:
    """The point files named, folders replaced by their point files (sorted, not recursive),
    without the files that are another input's default output (``scan_x4.ply`` beside
    ``scan.ply``), so a rerun does not upsample its own results."""
    from puup.io import POINT_SUFFIXES

    files: list[Path] = []
    for path in inputs:
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in POINT_SUFFIXES)
            if not found:
                raise InputError(f"folder {path} has no point files ({', '.join(POINT_SUFFIXES)})")
            files += found
        else:
            files.append(path)
    stems = {(f.parent.resolve(), f.stem, f.suffix.lower()) for f in files}

    def is_output(f: Path) -> bool:
        match = re.fullmatch(r"(.+)_x[0-9.]+", f.stem)
        return match is not None and (f.parent.resolve(), match.group(1), f.suffix.lower()) in stems

    kept = [f for f in files if not is_output(f)]
    return list(dict.fromkeys(kept))  # each file once, in the order given


def _upsample_many(files: list[Path], output: Optional[Path], *, model, noisy_model, precision, threads, device, engine, rate,
                   iters, seed, refine, spread, tiling, denoise, xyz_only, force, reconstruct, quiet, as_json, memory_check,
                   chunked) -> None:
    """`puup upsample A B ...` or a folder: one Upsampler (one engine session and one
    warm-up, and the noisy model loaded at the first noisy file) for every file; each output
    is written atomically beside its input, or into the folder -o. Every output is checked
    before any file is read."""
    import time

    from puup.api import Upsampler, default_output_path

    if chunked:
        raise InputError("chunked mode (--chunk-size, --buffer, --workers, --scheduler) takes one input file")
    if output is not None and not output.is_dir():
        raise InputError(f"-o {output} must be an existing folder when upsampling {len(files)} files; create it first")
    denoise = _parse_denoise(denoise)
    t0 = time.perf_counter()
    up = Upsampler(model, precision=precision, threads=threads, device=device, engine=engine, noisy_model=noisy_model)
    up.check_tiling(tiling)
    total = up.output_rate(rate=rate, iters=iters)
    outs = [up.check_output(f, None if output is None else output / default_output_path(f, total).name, rate=rate,
                            iters=iters, force=force) for f in files]
    if len(set(outs)) != len(outs):
        raise InputError("two inputs would write the same output (same name in different folders); give -o per folder")
    if reconstruct:
        for out in outs:
            _check_upsample_mesh(out, force)
    progress = _start_progress(quiet)
    task = progress.add_task("files", total=len(files)) if progress is not None else None
    summaries, written = [], []
    try:
        for f, out in zip(files, outs):
            try:
                done = up.upsample_file(f, out, force=force, xyz_only=xyz_only, rate=rate, iters=iters, seed=seed,
                                        refine=refine, spread=spread, tiling=tiling, denoise=denoise,
                                        check_memory=memory_check)
            except InputError as exc:
                kept = f"; the {len(written)} finished outputs are kept" if written else ""
                raise InputError(f"{f}: {exc.render()}{kept}") from None
            written.append(done.path)
            summaries.append(done.as_dict())
            if reconstruct:
                from puup.api import reconstruct as make_mesh

                mesh = make_mesh(done.path, force=force)
                summaries[-1]["mesh"] = str(mesh.path)
            if not as_json:
                sys.stdout.write(f"{done.path}\n")
            if progress is not None:
                progress.advance(task)
    finally:
        if progress is not None:
            progress.stop()
    seconds = time.perf_counter() - t0
    if as_json:
        print_json({"files": summaries, "seconds": seconds})
    if not quiet:
        points = sum(s["output_points"] for s in summaries)
        noisy = sum(s["noisy_model"] is not None for s in summaries)
        also = (f"; {noisy} noisy, upsampled with the noise-trained model {up.noisy_model_path.name} (--noisy-model none "
                "to denoise them for --model instead)") if noisy else ""
        say(f"Wrote {len(written)} files ({points:,} points; {seconds:.1f} s, {seconds / len(written):.2f} s per file{also})")


def _upsample_chunked(input: Path, output: Optional[Path], net, note: str, *, noisy_model, rate, iters, seed, refine, spread,
                      tiling, denoise, threads, xyz_only, force, reconstruct, quiet, as_json, chunk_size, buffer, workers,
                      scheduler) -> None:
    """`puup upsample` in chunks (puup.chunks): notes and a progress bar of chunks on stderr, the path or JSON on stdout."""
    from puup.chunks import UpsampleOptions, upsample_file_chunked

    if reconstruct:
        raise InputError("--reconstruct does not run on a chunked cloud; mesh a part of the output with puup reconstruct")
    from puup.api import default_output_path

    total_rate = rate if rate is not None else float(net.rate ** (iters or 1))
    out_path = output if output is not None else default_output_path(input, total_rate)
    if note and not quiet:
        say(f"Note: {note}")
    progress = _start_progress(quiet)
    task = progress.add_task("chunks", total=None) if progress is not None else None

    def on_chunk(done: int, total: int) -> None:
        if progress is not None:
            progress.update(task, completed=done, total=total)

    def on_note(message: str) -> None:
        if not quiet:
            (progress.console if progress is not None else err_console).print(escape(message), soft_wrap=True)

    options = UpsampleOptions(rate=rate, iters=iters, seed=seed, refine=refine, spread=spread, tiling=tiling, denoise=denoise,
                              xyz_only=xyz_only, threads=threads, device=net.device, engine=net.engine, precision=net.precision,
                              noisy_model=None if noisy_model is None else str(noisy_model))
    try:
        result = upsample_file_chunked(
            input, out_path, model_path=net.path, chunk_size=chunk_size, buffer=buffer, workers=workers, scheduler=scheduler,
            options=options, force=force, on_note=on_note, on_chunk=on_chunk,
        )
    finally:
        if progress is not None:
            progress.stop()
    if as_json:
        print_json(result.as_dict())
    else:
        sys.stdout.write(f"{result.output}\n")
    if not quiet:
        for line in result.notes:
            warn(line)
        resumed = f", {result.resumed_chunks} resumed" if result.resumed_chunks else ""
        if result.noisy_chunks:
            resumed += f", {result.noisy_chunks} noisy: the noise-trained model {Path(result.noisy_model).name}"
        say(
            f"Wrote {result.output} ({result.output_points:,} points = x{result.output_points / result.input_points:.3g} of "
            f"{result.input_points:,}; {result.chunks} chunks{resumed}, {result.engine}; {result.seconds:.1f} s)"
        )


def _check_upsample_mesh(points_path: Path, force: bool) -> None:
    """--reconstruct: the mesh beside the upsampled points must be writable too."""
    from puup.io import check_mesh_output
    from puup.meshing import default_mesh_path

    check_mesh_output(default_mesh_path(points_path), force=force)


@app.command(no_args_is_help=False)
def info(
    model: Optional[Path] = typer.Argument(None, help="ONNX model file \\[default: the bundled model].", show_default=False),
    as_json: bool = typer.Option(False, "--json", help="Print the metadata as JSON."),
    verbose: bool = typer.Option(False, "--verbose", help="Show tracebacks of failures."),
):
    """Print a model's metadata: rate, patch size, normalisation, training provenance.

    Example: puup info            (the bundled model)
             puup info runs/exp/model.onnx --json
    """
    from puup.model import Model, available_engines

    with handle_errors(verbose, arguments={"model": "MODEL"}):
        net = Model(model, probe=False)  # the metadata alone: a model with broken outputs can be inspected
        meta = net.info.metadata
        if as_json:
            print_json({"path": str(net.path), **meta})
            return
        from rich.table import Table

        training, scores = meta.get("training", {}), meta.get("metrics", {})
        rows = [
            ("format version", meta["puup_format_version"]),
            ("architecture", meta.get("architecture", "")),
            ("rate", f"x{meta['rate']}"),
            ("precision", net.info.precision),
            ("patch size", f"{meta['patch_size']} points in, {meta['rate'] * meta['patch_size']} out"),
            ("wide patches", f"multiples of {net.patch_multiple} points up to {net.max_patch_points:,} (--tiling cells)"
             if net.wide else "no: ball tiling only"),
            ("row input", f"yes ({meta['row_input']!r}): computes only the rows each patch keeps" if net.selects_rows
             else "no: computes every row of a patch"),
            ("normalisation", meta["normalisation"].get("type")),
            ("input ordering", meta["input_ordering"].get("type")),
            ("radii", meta["network"].get("radii")),
            ("residual output", meta["network"].get("residual")),
            ("trained on", f"{training.get('data', '?')} ({training.get('patches', '?')} patches, recipe {training.get('recipe', '?')})"),
            ("training", f"{training.get('steps', '?')} steps, {training.get('wall_time_s', '?')} s on {training.get('hardware', '?')}"),
            ("commit", training.get("commit", "?")),
        ]
        if "val_cd" in scores:
            rows.append(("validation", f"CD {_in_1e3(scores['val_cd'])}, P2S {_in_1e3(scores.get('val_p2s'))}"))
        engines = available_engines()
        missing = "" if "openvino" in engines else " (openvino: pip install 'puup[openvino]')"
        rows.append(("engines installed", ", ".join(engines) + missing))
        table = Table(title=escape(str(net.path)), show_header=False)
        for key, value in rows:
            table.add_row(escape(key), escape(str(value)))
        Console().print(table)
        say("All metadata: puup info --json")


def _in_1e3(value) -> str:
    """A metric for `puup info`: ``0.000333`` -> ``0.333e-3``; anything not a number as it is."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f"{value * 1e3:.3f}e-3"
    return "?" if value is None else str(value)

# ------------------------------------------------------------------ eval

EVAL_INPUT_PANEL = "Input"
EVAL_METRIC_PANEL = "Metrics"
EVAL_OUTPUT_PANEL = "Output"


def _eval_summary_table(title: str, values: dict):
    """Rich table of one shape's (or the pooled) metrics: raw, and scaled as the papers print them
    (deviation x1e2 as PU-Net; P2F, CD, HD x1e3 as PU-GAN/PU-GCN; NUC unscaled)."""
    from rich.table import Table

    table = Table(title=escape(title))
    for name in ("Metric", "Value", "x1e2 (PU-Net)", "x1e3 (PU-GCN)"):
        table.add_column(name, justify="left" if name == "Metric" else "right")
    table.add_row("P2F / deviation mean", f"{values['p2f_mean']:.6g}", f"{values['deviation_mean_in_1e-2']:.4f}",
                  f"{values['p2f_mean_in_1e-3']:.4f}")
    table.add_row("P2F / deviation std", f"{values['p2f_std']:.6g}", f"{values['deviation_std_in_1e-2']:.4f}",
                  f"{values['p2f_std_in_1e-3']:.4f}")
    for key, value in values["nuc"].items():
        table.add_row(f"NUC, disks of {key}", f"{value:.4f}", "", "")
    if values.get("cd") is not None:
        table.add_row("CD (squared, unit spheres)", f"{values['cd']:.6g}", "", f"{values['cd_in_1e-3']:.4f}")
        table.add_row("HD (PU-GAN: squared, summed)", f"{values['hd']:.6g}", "", f"{values['hd_in_1e-3']:.4f}")
        table.add_row("HD (max, not squared)", f"{values['hd_max']:.6g}", "", "")
    if values.get("emd") is not None:
        table.add_row("EMD" + ("" if values.get("emd_exact") else " (APPROX: subsets)"), f"{values['emd']:.6g}", "", "")
    return table


def _eval_shapes_table(shapes: list):
    """Rich table: one row per shape of a folder evaluation."""
    from rich.table import Table

    sizes = list(shapes[0]["nuc"])
    table = Table(title="Per shape")
    for name in ("Shape", "Points", "P2F mean e-3", f"NUC {sizes[0]}", f"NUC {sizes[-1]}", "CD e-3", "HD e-3"):
        table.add_column(name, justify="left" if name == "Shape" else "right")
    for s in shapes:
        nuc = list(s["nuc"].values())
        table.add_row(
            escape(s["name"]), f"{s['n_points']:,}", f"{s['p2f_mean_in_1e-3']:.4f}", f"{nuc[0]:.4f}", f"{nuc[-1]:.4f}",
            f"{s['cd_in_1e-3']:.4f}" if s.get("cd") is not None else "-",
            f"{s['hd_in_1e-3']:.4f}" if s.get("hd") is not None else "-",
        )
    return table


@app.command(name="eval", no_args_is_help=True)
def eval_command(
    pred: Path = typer.Argument(..., help="Predicted point set (.ply/.xyz/.txt/.pts/.pcd/.las), or a folder of them.", show_default=False),
    mesh: Optional[Path] = typer.Option(
        None, "--mesh", help="Ground-truth mesh (.off/.obj/.ply/.stl) of a single PRED file.",
        rich_help_panel=EVAL_INPUT_PANEL, show_default=False,
    ),
    gt: Optional[Path] = typer.Option(
        None, "--gt", help="Ground-truth points of a single PRED file, for CD, HD and EMD.",
        rich_help_panel=EVAL_INPUT_PANEL, show_default=False,
    ),
    mesh_dir: Optional[Path] = typer.Option(
        None, "--mesh-dir", help="Folder of meshes for a PRED folder, paired by file name (stem).",
        rich_help_panel=EVAL_INPUT_PANEL, show_default=False,
    ),
    gt_dir: Optional[Path] = typer.Option(
        None, "--gt-dir", help="Folder of ground-truth points for a PRED folder, paired by name.",
        rich_help_panel=EVAL_INPUT_PANEL, show_default=False,
    ),
    disks: int = typer.Option(
        defaults.NUC_DISKS, "--disks", "-D", min=1, help="NUC disks per shape (PU-Net: 1000).",
        rich_help_panel=EVAL_METRIC_PANEL,
    ),
    seed: int = typer.Option(
        defaults.SEED, "--seed", help="Seed of the disk centres (and EMD subsets); same seed, same numbers.",
        rich_help_panel=EVAL_METRIC_PANEL,
    ),
    normalise: bool = typer.Option(
        False, "--normalise", help="Report P2F in units of the mesh's bounding sphere (centroid, furthest vertex) "
        "instead of mesh units, for meshes not already in the unit sphere.", rich_help_panel=EVAL_METRIC_PANEL,
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON instead of tables.", rich_help_panel=EVAL_OUTPUT_PANEL),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or summary on stderr.", rich_help_panel=EVAL_OUTPUT_PANEL),
    verbose: bool = typer.Option(False, "--verbose", help="Show tracebacks of failures.", rich_help_panel=EVAL_OUTPUT_PANEL),
):
    """Score predicted points against the true surface: P2F (deviation), NUC, CD, HD, EMD.

    Formulas and conventions: docs/metrics.md. NUC pools all shapes of a folder.

    Example: puup eval chair_x4.xyz --mesh chair.off --gt chair_gt.xyz
             puup eval results/ --mesh-dir meshes/ --gt-dir gt/ --json
    """
    from puup import metrics

    with handle_errors(verbose):
        folder = pred.is_dir()
        if folder:
            if mesh is not None or gt is not None:
                raise InputError(f"{pred} is a folder: give --mesh-dir (and --gt-dir), not --mesh/--gt")
            if mesh_dir is None:
                raise InputError(f"{pred} is a folder: give --mesh-dir with a mesh of the same name for each file")
            count = len(metrics.pair_folder_files(pred, mesh_dir, gt_dir))
        else:
            if not pred.exists():
                raise InputError(f"prediction {pred} does not exist; check the path")
            if mesh_dir is not None or gt_dir is not None:
                raise InputError(f"{pred} is a file: give --mesh (and --gt), not --mesh-dir/--gt-dir")
            if mesh is None:
                raise InputError(f"give the ground-truth surface of {pred} with --mesh MESH")
            count = 1
        progress = _start_progress(quiet)
        task = progress.add_task("evaluating", total=count) if progress is not None else None

        def on_shape(name: str) -> None:
            if progress is not None:
                progress.update(task, description=f"evaluated {name}")
                progress.advance(task)

        from puup.api import evaluate

        try:
            result = evaluate(pred, mesh=mesh_dir if folder else mesh, gt=gt_dir if folder else gt,
                              n_disks=disks, seed=seed, normalise_mesh=normalise, **({"progress": on_shape} if folder else {}))
        finally:
            if progress is not None:
                progress.stop()
        shapes = result.shapes if folder else [result]
        if as_json:
            print_json(result.to_dict())
        else:
            out = Console()
            if folder:
                out.print(_eval_shapes_table([s.to_dict() for s in shapes]))
                out.print(_eval_summary_table(f"Pooled over {len(shapes)} shapes", result.pooled))
            else:
                out.print(_eval_summary_table(f"{pred.name} vs {mesh.name}", result.to_dict()))
        if not quiet:
            for s in shapes:
                if s.scale_note:
                    warn(f"{s.name}: {s.scale_note}")
            approx = any(s.emd_exact is False for s in shapes)
            seconds = result.seconds
            say(
                f"Evaluated {len(shapes)} shape{'s' * (len(shapes) != 1)} ({sum(s.n_points for s in shapes):,} points, "
                f"{disks} geodesic disks each; {seconds:.1f} s)"
                + ("; EMD approximate (random subsets)" if approx else "")
                + (" -> add --json for machine-readable numbers" if not as_json else "")
            )

# ------------------------------------------------------------------ reconstruct

NORMALS_PANEL = "Normals"
POISSON_PANEL = "Poisson"


@app.command(no_args_is_help=True)
def reconstruct(
    input: Path = typer.Argument(..., help="Point cloud to mesh: .ply, .xyz/.txt/.pts, .pcd or .las/.laz.", show_default=False),
    output: Optional[Path] = typer.Option(
        None, "--output", "-o", help="Mesh file: .ply, .obj or .stl by extension \\[default: INPUT_mesh.ply beside the input].",
        rich_help_panel=OUTPUT_PANEL, show_default=False,
    ),
    normals: str = typer.Option(
        "estimate", "--normals", help="'estimate' (PCA over neighbours, then orient) or 'keep' the file's oriented normals.",
        rich_help_panel=NORMALS_PANEL,
    ),
    orient_k: int = typer.Option(
        defaults.ORIENT_K, "--orient-k", help="Neighbours of the graph along which orientation propagates.",
        rich_help_panel=NORMALS_PANEL,
    ),
    depth: int = typer.Option(
        defaults.POISSON_DEPTH, "--depth", "-d", help=f"Poisson octree depth, 1..{defaults.POISSON_MAX_DEPTH}: +1 doubles the resolution.",
        rich_help_panel=POISSON_PANEL,
    ),
    scale: float = typer.Option(
        defaults.POISSON_SCALE, "--scale", help="Reconstruction cube over the points' bounding cube (>= 1).",
        rich_help_panel=POISSON_PANEL,
    ),
    linear_fit: bool = typer.Option(False, "--linear-fit", help="Place surface vertices by linear interpolation.", rich_help_panel=POISSON_PANEL),
    trim_quantile: float = typer.Option(
        defaults.TRIM_QUANTILE, "--trim-quantile", help="Remove this fraction of lowest-density vertices (0 disables).",
        rich_help_panel=POISSON_PANEL,
    ),
    threads: int = typer.Option(
        defaults.POISSON_THREADS, "--threads", "-t",
        help="Poisson solver threads: more is faster, but only 1 gives the same mesh bit for bit.",
        rich_help_panel=POISSON_PANEL,
    ),
    force: bool = typer.Option(False, "--force", "-f", help="Overwrite the output if it exists.", rich_help_panel=OUTPUT_PANEL),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or summary on stderr.", rich_help_panel=OUTPUT_PANEL),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout instead of the path.", rich_help_panel=OUTPUT_PANEL),
    verbose: bool = typer.Option(False, "--verbose", help="Show tracebacks of failures.", rich_help_panel=OUTPUT_PANEL),
):
    """Mesh a point cloud: normals, screened Poisson, trim low-density parts, drop small pieces.

    Example: puup reconstruct scan_x4.ply                  (writes scan_x4_mesh.ply)
             puup reconstruct scan.pcd -o scan.obj --depth 10
    """
    from puup.api import reconstruct as make_mesh

    with handle_errors(verbose):
        progress = None
        if not quiet and err_console.is_terminal:  # a spinner off a terminal only leaves a blank line
            from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

            progress = Progress(
                SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=err_console, transient=True,
            )
            progress.start()
        tasks: list = []

        def on_stage(name: str) -> None:
            if progress is not None:
                if tasks:
                    progress.update(tasks[-1], visible=False)
                tasks.append(progress.add_task(escape(name), total=None))

        try:
            result = make_mesh(
                input, output, force=force, normals=normals, depth=depth, scale=scale, linear_fit=linear_fit,
                trim_quantile=trim_quantile, orient_k=orient_k, threads=threads, on_stage=on_stage,
            )
        finally:
            if progress is not None:
                progress.stop()
        rec = result.reconstruction
        if as_json:
            print_json(result.as_dict())
        else:
            sys.stdout.write(f"{result.path}\n")
        if not quiet:
            if result.dropped_nonfinite:
                warn(f"dropped {result.dropped_nonfinite:,} points with non-finite coordinates")
            if rec.orientation_note:
                warn(rec.orientation_note)
            say(result.summary())


# ------------------------------------------------------------------ train
# The flags of `puup train` that override a setting of the recipe, by the setting's path in training.config.
_TRAIN_OVERRIDES = {
    "seed": "--seed",
    "validation.val_every": "--val-every",
    "validation.val_noise": "--val-noise",
    "schedule.batch_size": "--batch-size",
    "schedule.learning_rate": "--lr",
    "loss.kind": "--loss",
    "loss.repulsion_h": "--repulsion-h",
    "sampler.jitter_sigma": "--jitter",
    "sampler.noise_max": "--noise",
    "sampler.noise_fraction": "--noise-fraction",
    "sampler.nonuniform_fraction": "--nonuniform",
    "sampler.fps_fraction": "--fps-inputs",
    "patches.patches_per_mesh": "--patches-per-mesh",
    "denoised.noise": "--denoised-noise",
}
# The argument or flag behind each parameter name training.config's errors use (TrainOptions fields, settings).
_TRAIN_FLAGS = {
    "data_dir": "DATA", "name": "--name", "recipe": "--config", "resume": "--resume", "device": "--device",
    "val_dir": "--val", "init": "--init", "threads": "--threads", "steps": "--steps", "max_minutes": "--max-minutes",
    "max_cpu_minutes": "--max-cpu-minutes",
    **{path.rpartition(".")[2]: flag for path, flag in _TRAIN_OVERRIDES.items()},
}


def _recipe_default(path: str) -> str:
    """Help text for a setting's default: its value in each recipe of training.config (no markup brackets)."""
    from training.config import CONFIGS

    def text(value) -> str:
        return (", ".join(map(str, value)) or "none") if isinstance(value, tuple) else str(value)

    shown = {name: text(cfg.get(path)) for name, cfg in CONFIGS.items()}
    if len(set(shown.values())) == 1:
        return f"Default: {next(iter(shown.values()))} (the recipe's)."
    return "Default: the recipe's (" + ", ".join(f"{name} {v}" for name, v in shown.items()) + ")."


def _parse_settings(settings: list[str]) -> dict:
    """``--set`` values ``SECTION.FIELD=VALUE`` as ``{key: value}``: VALUE parsed as JSON (``0``, ``[1, 2]``,
    ``true``), else kept as the string; a key given twice or an item without ``=`` is an InputError."""
    out: dict = {}
    for item in settings:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InputError(f"--set needs SECTION.FIELD=VALUE, e.g. --set loss.alpha=0, got {item!r}")
        if key in out:
            raise InputError(f"--set {key} is given twice; give each setting once")
        try:
            out[key] = json.loads(text)
        except ValueError:
            out[key] = text.strip()
    return out


def _train_error(exc: InputError) -> InputError:
    """An error of training/ as `puup train` reports it: each parameter it names spelled as the flag that sets it
    (parameters no flag sets keep their names)."""
    return InputError(exc.render(lambda param: _TRAIN_FLAGS.get(param, param)))


@app.command(no_args_is_help=True)
def train(
    data: Path = typer.Argument(..., help="Folder of training meshes (.off .obj .ply .stl).", show_default=False),
    name: str = typer.Option("default", "--name", "-n", help="Run name: the run lives in RUNS/NAME.", rich_help_panel="Run"),
    runs: Path = typer.Option(Path("runs"), "--runs", help="Folder holding the runs.", rich_help_panel="Run"),
    config: str = typer.Option("fast", "--config", "-c", help="Recipe of training/config.py: 'fast' (256 -> 1024, CPU) or 'paper' (1024 -> 4096); the options below override its settings.", rich_help_panel="Recipe"),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="Stop after this many minutes of this invocation. Default: no time limit.", rich_help_panel="Budget", show_default=False),
    max_cpu_minutes: Optional[float] = typer.Option(None, "--max-cpu-minutes", help="Stop after this many minutes of this process's CPU time (all threads, validation included): a budget other work on the machine does not shrink. Default: no limit.", rich_help_panel="Budget", show_default=False),
    steps: Optional[int] = typer.Option(None, "--steps", help="Stop at this total step count. Default: the recipe's epochs over the patch set.", rich_help_panel="Budget", show_default=False),
    resume: bool = typer.Option(False, "--resume", help="Continue RUNS/NAME from its last checkpoint.", rich_help_panel="Run"),
    seed: Optional[int] = typer.Option(None, "--seed", help=f"Seed of initialisation, batches and augmentation. {_recipe_default('seed')}", rich_help_panel="Run", show_default=False),
    device: str = typer.Option("cpu", "--device", help="torch device: cpu or cuda.", rich_help_panel="Run"),
    val: Optional[Path] = typer.Option(None, "--val", help="Folder of validation meshes. Default: a 'val' folder beside DATA, if any.", rich_help_panel="Run", show_default=False),
    val_every: Optional[int] = typer.Option(None, "--val-every", help=f"Validate (and checkpoint) every this many steps; 0 = only at the end. {_recipe_default('validation.val_every')}", rich_help_panel="Run", show_default=False),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help=f"Patches per step. {_recipe_default('schedule.batch_size')}", rich_help_panel="Recipe", show_default=False),
    lr: Optional[float] = typer.Option(None, "--lr", help=f"Initial learning rate. {_recipe_default('schedule.learning_rate')}", rich_help_panel="Recipe", show_default=False),
    loss: Optional[str] = typer.Option(None, "--loss", help=f"Reconstruction loss: emd or chamfer. {_recipe_default('loss.kind')}", rich_help_panel="Recipe", show_default=False),
    repulsion_h: Optional[float] = typer.Option(None, "--repulsion-h", help=f"Repulsion kernel width h in patch units. {_recipe_default('loss.repulsion_h')}", rich_help_panel="Recipe", show_default=False),
    jitter: Optional[float] = typer.Option(None, "--jitter", help=f"Gaussian noise sigma on inputs (patch radius 1), for noise robustness. {_recipe_default('sampler.jitter_sigma')}", rich_help_panel="Recipe", show_default=False),
    noise: Optional[float] = typer.Option(None, "--noise", help=f"Noise augmentation: largest per-patch Gaussian sigma on inputs (patch radius 1); each noisy patch draws its sigma in [0, NOISE]. {_recipe_default('sampler.noise_max')}", rich_help_panel="Recipe", show_default=False),
    noise_fraction: Optional[float] = typer.Option(None, "--noise-fraction", help=f"Fraction of patches that get the noise augmentation. {_recipe_default('sampler.noise_fraction')}", rich_help_panel="Recipe", show_default=False),
    val_noise: Optional[str] = typer.Option(None, "--val-noise", help=f"Also validate on inputs with these noise levels (comma-separated, x bounding-box diagonal), e.g. 0.01. {_recipe_default('validation.val_noise')}", rich_help_panel="Run", show_default=False),
    nonuniform: Optional[float] = typer.Option(None, "--nonuniform", help=f"Fraction of patches with non-uniform input subsets. {_recipe_default('sampler.nonuniform_fraction')}", rich_help_panel="Recipe", show_default=False),
    fps_inputs: Optional[float] = typer.Option(None, "--fps-inputs", help=f"Fraction of patches whose input is an evenly spaced (farthest-point) subset. {_recipe_default('sampler.fps_fraction')}", rich_help_panel="Recipe", show_default=False),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from the weights of this checkpoint (.pt of the same recipe) or model (.onnx), e.g. to fine-tune. Default: random weights.", rich_help_panel="Run", show_default=False),
    patches_per_mesh: Optional[int] = typer.Option(None, "--patches-per-mesh", help=f"Patches cut from each mesh. {_recipe_default('patches.patches_per_mesh')}", rich_help_panel="Recipe", show_default=False),
    denoised_noise: Optional[str] = typer.Option(None, "--denoised-noise", help="Train a noise-trained model (for puup upsample --noisy-model) on what puup's noisy path gives it: Poisson-disk samples of each mesh with Gaussian noise of a sigma in LOW,HIGH x its bounding-box diagonal, denoised as puup upsample denoises them for that model; validated on noisy inputs only (--val-noise, default LOW,HIGH). Default: off.", rich_help_panel="Recipe", show_default=False),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads. Default: torch's.", rich_help_panel="Run", show_default=False),
    settings: list[str] = typer.Option([], "--set", help="Any setting of training/config.py as SECTION.FIELD=VALUE (VALUE in JSON, or a bare string), repeatable, e.g. --set loss.alpha=0 --set network.aggregation=last. Default: none.", rich_help_panel="Recipe", show_default=False),
    export: bool = typer.Option(True, "--export/--no-export", help="Export best.pt to RUNS/NAME/model.onnx at the end.", rich_help_panel="Run"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar.", rich_help_panel="Run"),
    verbose: bool = typer.Option(False, "--verbose", help="Show tracebacks of failures.", rich_help_panel="Run"),
):
    """Train PU-Net on your meshes with torch and export it to ONNX (needs torch: the train extra).

    Example: puup train meshes/train --max-minutes 30 --name mine
             puup upsample scan.ply --model runs/mine/model.onnx
    """
    with handle_errors(verbose):
        from training.config import TrainOptions

        if val is None and (data.parent / "val").is_dir() and data.resolve() != (data.parent / "val").resolve():
            val = data.parent / "val"
        levels = None
        if val_noise is not None:
            try:
                levels = tuple(float(v) for v in val_noise.split(",") if v.strip())
            except ValueError:
                raise InputError(f"--val-noise must be comma-separated numbers, e.g. 0.005,0.01, got {val_noise!r}") from None
        pair_noise = None
        if denoised_noise is not None:
            try:
                pair_noise = tuple(float(v) for v in denoised_noise.split(","))
            except ValueError:
                pair_noise = ()
            if len(pair_noise) != 2:
                raise InputError(f"--denoised-noise must be two numbers LOW,HIGH, e.g. 0.0025,0.015, got {denoised_noise!r}")
        given = {"--seed": seed, "--val-every": val_every, "--val-noise": levels, "--batch-size": batch_size, "--lr": lr,
                 "--loss": loss, "--repulsion-h": repulsion_h, "--jitter": jitter, "--noise": noise,
                 "--noise-fraction": noise_fraction, "--nonuniform": nonuniform, "--fps-inputs": fps_inputs,
                 "--patches-per-mesh": patches_per_mesh, "--denoised-noise": pair_noise}
        overrides = {path: given[flag] for path, flag in _TRAIN_OVERRIDES.items() if given[flag] is not None}
        for key, value in _parse_settings(settings).items():
            if key in overrides:
                raise InputError(f"--set {key} repeats {_TRAIN_OVERRIDES[key]}; give the setting once")
            overrides[key] = value
        opts = TrainOptions(
            data_dir=data, name=name, runs_dir=runs, recipe=config, max_minutes=max_minutes, max_cpu_minutes=max_cpu_minutes,
            steps=steps, resume=resume, device=device, val_dir=val, init=init, threads=threads, export=export,
            overrides=overrides,
        )
        try:
            cfg = opts.resolved()
            try:
                from training.checkpoint import load_checkpoint
                from training.loop import load_init_checkpoint, train as run_training
            except ImportError as exc:
                raise InputError(f"puup train needs torch ({exc}); install with: pip install torch==2.13.0 'puup[train]'") from None
            # Read the checkpoint a run starts from now, so a bad file fails before the patches are built.
            if init is not None and not resume:
                load_init_checkpoint(init, cfg)
            if resume:
                load_checkpoint(opts.run_dir / "last.pt")
        except InputError as exc:
            raise _train_error(exc) from None
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        progress = Progress(
            TextColumn("training"), BarColumn(), TextColumn("step {task.fields[step]} loss {task.fields[loss]:.4f}"),
            TimeElapsedColumn(), TimeRemainingColumn(), console=err_console, disable=quiet,
        )
        task = progress.add_task("train", total=1.0, step=0, loss=float("nan"))

        def on_step(step: int, fraction: float, parts: dict) -> None:
            progress.update(task, completed=fraction, step=step, loss=parts["loss"])

        def log(msg: str) -> None:
            if not quiet:
                progress.console.print(msg)

        with progress:
            result = run_training(opts, on_step=on_step, log=log)
        sys.stdout.write(f"{result.model_path or result.run_dir / 'best.pt'}\n")
        if not quiet:
            cd = result.best.get("val_cd")
            score = f", best val CD {cd * 1e3:.3f}e-3 at step {result.best.get('step')}" if cd is not None else ""
            flag = "--noisy-model" if cfg.denoised.noise else "--model"
            after = (f"puup upsample SCAN {flag} {result.model_path}" if result.model_path
                     else f"python -m export {result.run_dir / 'best.pt'} -o model.onnx")
            err_console.print(f"Trained {result.steps} steps in {result.seconds / 60:.1f} min{score} -> {after}")


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
