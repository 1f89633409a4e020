"""Independent readers of a Parquet file written by gravity_ft::io::columnar (DESIGN.md §7).

Usage: check_parquet.py FILE BATCH_SIZES

BATCH_SIZES is a comma-separated list of the batch sizes the Rust test wrote (empty batches
included). Row k (0-based over the whole file) holds, exactly as tests/it/columnar.rs makes it:

    x    Float64  NaN when k % 5 == 0, else k / 7 - 3   (IEEE division: identical in Rust)
    n    Int64    i64::MIN at k == 1, i64::MAX at k == 2, else k * k - 1000
    flag Boolean  k % 3 == 0
    name Utf8     "12" at k == 0, 'a,"b"' at k == 1, "" at k == 2, else "s<k>"

Checks with pyarrow: the schema (float64, int64, bool, a string type), one row group per
non-empty batch with the batch's row count, and every value (bit-for-bit for floats); then the
same with polars (Python). Prints one summary line and exits non-zero on any mismatch.
"""

import math
import struct
import sys

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq


def expected(n_rows):
    x, n, flag, name = [], [], [], []
    for k in range(n_rows):
        x.append(math.nan if k % 5 == 0 else k / 7 - 3)
        n.append(-(2**63) if k == 1 else (2**63 - 1 if k == 2 else k * k - 1000))
        flag.append(k % 3 == 0)
        name.append("12" if k == 0 else ('a,"b"' if k == 1 else ("" if k == 2 else f"s{k}")))
    return x, n, flag, name


def bits(v):
    return struct.unpack("<Q", struct.pack("<d", v))[0]


def same_floats(got, want):
    return len(got) == len(want) and all(
        (math.isnan(a) and math.isnan(b)) or bits(a) == bits(b) for a, b in zip(got, want)
    )


def fail(msg):
    print(f"FAIL: {msg}")
    sys.exit(1)


def main():
    path = sys.argv[1]
    sizes = [int(s) for s in sys.argv[2].split(",") if s]
    groups = [s for s in sizes if s > 0]
    n_rows = sum(sizes)
    x, n, flag, name = expected(n_rows)

    # pyarrow: metadata, schema, values.
    meta = pq.ParquetFile(path).metadata
    if meta.num_row_groups != len(groups):
        fail(f"pyarrow: {meta.num_row_groups} row groups, expected {len(groups)}")
    for i, size in enumerate(groups):
        if meta.row_group(i).num_rows != size:
            fail(f"pyarrow: row group {i} has {meta.row_group(i).num_rows} rows, expected {size}")
    t = pq.read_table(path)
    if t.column_names != ["x", "n", "flag", "name"]:
        fail(f"pyarrow: columns {t.column_names}")
    types = [f.type for f in t.schema]
    if types[0] != pa.float64() or types[1] != pa.int64() or types[2] != pa.bool_():
        fail(f"pyarrow: types {types}")
    if not (
        pa.types.is_string(types[3])
        or pa.types.is_large_string(types[3])
        or pa.types.is_string_view(types[3])
    ):
        fail(f"pyarrow: name is {types[3]}, not a string type")
    if t.num_rows != n_rows:
        fail(f"pyarrow: {t.num_rows} rows, expected {n_rows}")
    if any(t.column(c).null_count for c in range(4)):
        fail("pyarrow: nulls")
    if not same_floats(t.column("x").to_pylist(), x):
        fail("pyarrow: x differs")
    if t.column("n").to_pylist() != n:
        fail("pyarrow: n differs")
    if t.column("flag").to_pylist() != flag:
        fail("pyarrow: flag differs")
    if t.column("name").to_pylist() != name:
        fail("pyarrow: name differs")

    # polars (Python): schema and values.
    df = pl.read_parquet(path)
    want_schema = {"x": pl.Float64, "n": pl.Int64, "flag": pl.Boolean, "name": pl.String}
    if dict(df.schema) != want_schema:
        fail(f"polars: schema {dict(df.schema)}")
    if df.height != n_rows:
        fail(f"polars: {df.height} rows")
    if not same_floats(df["x"].to_list(), x):
        fail("polars: x differs")
    if df["n"].to_list() != n or df["flag"].to_list() != flag or df["name"].to_list() != name:
        fail("polars: n/flag/name differ")

    print(
        f"OK {n_rows} rows, {meta.num_row_groups} row groups, pyarrow types {[str(s) for s in types]}"
    )


if __name__ == "__main__":
    main()
