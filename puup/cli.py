"""The `puup` command line: parses options and delegates; no work is done here.

stdout carries results only (written paths, or JSON with --json); logs and progress go to
stderr. Bad values or files exit 2 with ``Error: ...``; runtime failures exit 1.
"""

from __future__ import annotations

import json
import sys
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from puup.errors import InputError, PuupError

app = typer.Typer(
    name="puup",
    help="Make sparse, uneven point clouds dense and uniform with PU-Net (CPU, onnxruntime).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

err_console = Console(stderr=True, highlight=False)


@contextmanager
def handle_errors(verbose: bool = False):
    """Map exceptions to the exit codes of the house style: 2 for bad input, 1 for failures."""
    try:
        yield
    except InputError as exc:
        err_console.print(f"[red]Error:[/red] {exc}", soft_wrap=True)
        raise typer.Exit(2)
    except (typer.Exit, typer.Abort, KeyboardInterrupt):
        raise
    except Exception as exc:  # noqa: BLE001 - every other failure is a one-line exit 1
        if verbose:
            traceback.print_exc(file=sys.stderr)
        msg = str(exc) or type(exc).__name__
        err_console.print(f"[red]Failed:[/red] {msg}", soft_wrap=True)
        raise typer.Exit(1)


def print_json(obj) -> None:
    """Write one JSON document to stdout."""
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")


# ------------------------------------------------------------------ upsample / info
# (filled in below)

# ------------------------------------------------------------------ eval
# (puup eval: see puup/metrics.py)

# ------------------------------------------------------------------ reconstruct
# (puup reconstruct: see puup/reconstruct.py)

# ------------------------------------------------------------------ train
# (puup train: see training/)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
