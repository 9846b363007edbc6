"""Reading .rrd recordings back with the rerun SDK's own reader and the ``rerun`` CLI."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

RERUN = str(Path(sys.executable).with_name("rerun"))  # the console script (a wrapper process)


def rerun_binary() -> str:
    """The CLI binary itself: .venv/bin/rerun runs it as a child, so terminating the wrapper
    would leave the binary (and its connection) running."""
    import rerun_cli

    return str(Path(rerun_cli.__file__).with_name("rerun"))


def cli_env(home: Path) -> dict:
    """Environment for the rerun CLI: its config/analytics files under ``home``, analytics off
    before the first real command (it prints a notice and writes a config on first use)."""
    env = dict(
        os.environ,
        XDG_CONFIG_HOME=str(home / "config"),
        XDG_DATA_HOME=str(home / "data"),
        XDG_CACHE_HOME=str(home / "cache"),
        HOME=str(home),
    )
    subprocess.run([RERUN, "analytics", "disable"], env=env, capture_output=True, timeout=30, check=True)
    return env


def chunks(path: Path, *, store=None, streaming: bool = False) -> list:
    if streaming:  # a file without footer (still being written): whole-file scan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return list(RrdReader(path).stream().to_chunks())
    reader = RrdReader(path)
    if store is not None:
        return list(reader.stream(store=store).to_chunks())
    return list(reader.store().stream().to_chunks())  # the indexed reader: needs the footer/manifest


def by_entity(all_chunks) -> dict[str, list]:
    grouped = defaultdict(list)
    for chunk in all_chunks:
        grouped[chunk.entity_path].append(chunk)
    return grouped


def rows(grouped, path: str, *, static: bool = False) -> int:
    """Rows of an entity's temporal (or static) chunks."""
    return sum(c.num_rows for c in grouped.get(path, []) if c.is_static == static)


def column(grouped, path: str, name: str) -> list:
    """One column of an entity over all its chunks that have it, in sim_time order (static: as stored)."""
    found = []
    for chunk in grouped[path]:
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if name not in names:
            continue
        array = batch.column(names.index(name))
        values = array.cast(pa.int64()).to_pylist() if name == "sim_time" else array.to_pylist()
        sim = (
            batch.column(names.index("sim_time")).cast(pa.int64()).to_pylist()
            if "sim_time" in names
            else [0] * len(values)
        )
        found.extend(zip(sim, range(len(values)), values, strict=False))
    return [v for _, _, v in sorted(found, key=lambda r: (r[0], r[1]))]


def timeline(grouped, path: str, name: str) -> np.ndarray:
    return np.array(column(grouped, path, name))


def trail_points(path: Path) -> int | None:
    try:
        return rows(by_entity(chunks(path, streaming=True)), "/end_effector/trail")
    except Exception:  # noqa: BLE001 -- a file caught mid-write
        return None


def verify(path: Path, env: dict) -> None:
    result = subprocess.run([RERUN, "rrd", "verify", str(path)], env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "verified without error" in result.stdout + result.stderr
