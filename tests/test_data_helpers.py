"""Shared helpers of the data-side tests (no tests here): the CLI app, parquet tampering, env."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_CACHE", tempfile.mkdtemp(prefix="imaginenav-test-hfds-"))

import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402


def cli_app():
    """The real ``cli.app`` when it imports; otherwise an app with the same data commands."""
    try:
        from cli import app

        return app
    except ImportError:  # another package's commands may not exist yet
        import typer

        from imaginenav_data import commands

        app = typer.Typer(pretty_exceptions_enable=False)
        bench = typer.Typer()
        app.command("build-dataset")(commands.build_dataset)
        bench.command("dataset")(commands.bench_dataset)
        app.add_typer(bench, name="bench")
        return app


def run_cli(*args):
    from typer.testing import CliRunner

    return CliRunner().invoke(cli_app(), [str(a) for a in args], catch_exceptions=False)


def assert_clean_failure(result, out: Path, *needles: str) -> str:
    """Exit code != 0, exactly one error line naming each needle, and no output folder left."""
    assert result.exit_code != 0, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert line.startswith("imaginenav: error: "), line
    for n in needles:
        assert str(n) in line, (n, line)
    out = Path(out)
    assert not out.exists(), f"{out} exists after a failure"
    leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    assert not leftovers, leftovers
    return line


def rewrite_parquet(src: Path, dst: Path, *, table_fn=None, meta_fn=None) -> Path:
    """Copy an imaginenav parquet file row group by row group, letting ``table_fn(rg, table)`` and
    ``meta_fn(metadata dict[bytes, bytes])`` change it (to make bad inputs)."""
    pf = pq.ParquetFile(str(src))
    md = dict(pf.metadata.metadata or {})
    md.pop(b"ARROW:schema", None)
    if meta_fn is not None:
        md = meta_fn(md) or md
    tables = [pf.read_row_group(i) for i in range(pf.num_row_groups)]
    if table_fn is not None:
        tables = [table_fn(i, t) for i, t in enumerate(tables)]
    schema = tables[0].schema.with_metadata(None)
    w = pq.ParquetWriter(str(dst), schema)
    for t in tables:
        if t is not None:
            w.write_table(t.cast(schema) if t.schema != schema else t, row_group_size=max(t.num_rows, 1))
    w.add_key_value_metadata(md)
    w.close()
    return dst


def replace_column(table: pa.Table, name: str, values) -> pa.Table:
    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), pa.array(values, table.schema.field(i).type))


def episodes_meta(md: dict) -> list:
    return json.loads(md[b"imaginenav.episodes"])
