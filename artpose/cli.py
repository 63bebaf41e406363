"""The artpose command line: one typer app. Every command parses its options and calls one library
function; imports happen inside each command so ``artpose --help`` stays fast. An ArtposeError
becomes one line on stderr and exit code 2.

Commands are grouped in sections below, one per package that provides them.
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, no_args_is_help=True,
                  help="Articulated-object 6D pose estimation from one partial point cloud.")
data_app = typer.Typer(no_args_is_help=True, help="Make and inspect benchmark splits.")
app.add_typer(data_app, name="data")


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log at INFO level.")) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


# ---------------------------------------------------------------- methods and estimate (artpose.pipeline)
@app.command("methods")
def methods_cmd() -> None:
    """List the registered methods, one line each."""
    from artpose.registry import list_methods

    for spec in list_methods():
        mode = "refine+global" if spec.global_mode else "refine"
        typer.echo(f"{spec.name:<28} [{mode}] {spec.description}")


# ---------------------------------------------------------------- entry point
def main() -> None:
    from artpose.errors import ArtposeError

    try:
        app()
    except ArtposeError as exc:
        msg = " ".join(str(exc).split())
        typer.echo(f"artpose: error: {msg}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
