"""The `coko` command: a thin typer app over library functions (one library call per command)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from cokoslam import __version__
from cokoslam.errors import CokoError

app = typer.Typer(
    name="coko",
    help="Coko-SLAM: multi-agent RGB-D Gaussian-splatting SLAM with compact submaps.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
dataset_app = typer.Typer(help="Inspect datasets.", no_args_is_help=True)
config_app = typer.Typer(help="Inspect configurations.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
app.add_typer(config_app, name="config")

_state = {"debug": False}


def _version_callback(value: bool) -> None:
    if value:
        from cokoslam.rasterizer import available_backends

        typer.echo(f"coko-slam {__version__} (backends: {', '.join(available_backends())})")
        raise typer.Exit()


@app.callback()
def _root(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks and debug logs.")] = False,
    version: Annotated[
        Optional[bool],
        typer.Option("--version", callback=_version_callback, is_eager=True, help="Print the version and check the native module."),
    ] = None,
) -> None:
    _state["debug"] = debug
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def main() -> None:
    """Console entry point: library errors become one line on stderr and exit code 2."""
    try:
        app()
    except CokoError as exc:
        if _state["debug"]:
            raise
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":  # pragma: no cover
    main()
