"""Stream Arrow record batches as Parquet, CSV or JSON bytes, one batch at a time, and a
directory as a zip archive, one chunk at a time."""

from __future__ import annotations

import io
import json
import math
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

ZIP_CHUNK_BYTES = 1 << 20  # read from each file, compressed and handed on at a time


class _Chunks(io.RawIOBase):
    """A write-only file whose written bytes are taken out as they come."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._position = 0

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:  # type: ignore[override]
        b = bytes(data)
        self._parts.append(b)
        self._position += len(b)
        return len(b)

    def tell(self) -> int:
        return self._position

    def take(self) -> bytes:
        out, self._parts = b"".join(self._parts), []
        return out


def parquet_stream(reader: pa.RecordBatchReader) -> Iterator[bytes]:
    sink = _Chunks()
    with pq.ParquetWriter(sink, reader.schema) as writer:
        for batch in reader:
            writer.write_batch(batch)
            yield sink.take()
    yield sink.take()  # the footer


def csv_stream(reader: pa.RecordBatchReader) -> Iterator[bytes]:
    sink = _Chunks()
    with pacsv.CSVWriter(sink, reader.schema) as writer:
        yield sink.take()
        for batch in reader:
            writer.write_batch(batch)
            yield sink.take()
    yield sink.take()


def _clean(value):
    return None if isinstance(value, float) and not math.isfinite(value) else value


def json_stream(reader: pa.RecordBatchReader) -> Iterator[bytes]:
    """A JSON array of row objects."""
    yield b"["
    first = True
    for batch in reader:
        rows = batch.to_pylist()
        if not rows:
            continue
        text = ",".join(json.dumps({k: _clean(v) for k, v in row.items()}) for row in rows)
        yield (text if first else "," + text).encode()
        first = False
    yield b"]"


def zip_stream(root: Path) -> Iterator[bytes]:
    """The files under ``root`` as a zip archive (paths relative to ``root``), never more than a
    chunk of a file in memory."""
    sink = _Chunks()
    with zipfile.ZipFile(sink, "w") as archive:
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            info = zipfile.ZipInfo.from_file(path, path.relative_to(root).as_posix())
            info.compress_type = zipfile.ZIP_DEFLATED
            with path.open("rb") as source, archive.open(info, "w") as target:
                while chunk := source.read(ZIP_CHUNK_BYTES):
                    target.write(chunk)
                    yield sink.take()
    yield sink.take()  # the central directory
