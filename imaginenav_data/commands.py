"""CLI commands of the data side (``build-dataset``, ``bench dataset``). Heavy imports stay inside."""

from __future__ import annotations

import typer


def build_dataset() -> None:
    """Build (O_t, P_t+T) Where2Imagine pairs from trajectory datasets. (being written)"""
    raise typer.Exit(2)


def bench_dataset() -> None:
    """Measure build-dataset and trajectory I/O speed. (being written)"""
    raise typer.Exit(2)
