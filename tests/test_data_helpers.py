"""Shared helpers of the data-side tests (no tests here): the CLI app, parquet tampering, env."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
if "HF_DATASETS_CACHE" not in os.environ:
    import atexit
    import shutil

    _cache = tempfile.mkdtemp(prefix="imaginenav-test-hfds-")
    atexit.register(shutil.rmtree, _cache, True)
    os.environ["HF_DATASETS_CACHE"] = _cache

import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402


def cli_app():
    """The real ``cli.app`` when it imports; otherwise an app with the same data commands."""
    try:
        from imaginenav_eval.cli.app import app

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
    """Exit code 2, exactly one error line naming each needle, and no output folder left."""
    assert result.exit_code == 2, (result.exit_code, result.output)
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert line.startswith("imaginenav: error: "), line
    for n in needles:
        assert str(n) in line, (n, line)
    out = Path(out)
    assert not out.exists(), f"{out} exists after a failure"
    leftovers = ([p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
                 if out.parent.is_dir() else [])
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


TESTS_DIR = Path(__file__).resolve().parent
REPO_DIR = TESTS_DIR.parent


def cli_subprocess(*args, cwd=None, env=None, timeout=120):
    """Run the CLI in a fresh interpreter (real stderr: library logging included); returns
    ``subprocess.CompletedProcess`` with text ``stdout``/``stderr``."""
    import subprocess
    import sys

    code = ("import sys; sys.path.insert(0, sys.argv[1]); import test_data_helpers as h; "
            "h.cli_app()(args=sys.argv[2:], prog_name='imaginenav')")
    full_env = {**os.environ, "PYTHONPATH": str(REPO_DIR), **(env or {})}
    return subprocess.run([sys.executable, "-c", code, str(TESTS_DIR), *[str(a) for a in args]], cwd=cwd,
                          env=full_env, capture_output=True, text=True, timeout=timeout)


def assert_clean_failure_lines(stderr: str, returncode: int, out: Path, *needles: str) -> str:
    """Like :func:`assert_clean_failure` for a subprocess run."""
    assert returncode == 2, (returncode, stderr)
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("imaginenav: error: "), lines[0]
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    assert not Path(out).exists()
    return lines[0]
