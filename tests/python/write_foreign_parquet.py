"""Writes Parquet files as other tools do, for gravity-ft's reader (tests/it/columnar.rs).

usage: write_foreign_parquet.py DIR

- ok.parquet: pyarrow defaults (snappy, nullable columns, dictionary pages), two row groups of 3
  rows: float64 `x` with a null in row 5, float32 `y`, int32 `n`, uint32 `u`, bool `b`, string `s`.
- null_int.parquet: an int64 column with a null in row 4 (1-based), in the second of three row
  groups.
- date.parquet: a date32 column (INT32 with a DATE logical type).
- zstd.parquet: what polars writes by default (zstd), float64 `x` only.
"""
import sys
import datetime
import pyarrow as pa
import pyarrow.parquet as pq

d = sys.argv[1]
ok = pa.table(
    {
        "x": pa.array([0.5, 1.5, 2.5, 3.5, None, 5.5], pa.float64()),
        "y": pa.array([0.25, -1.0, 2.0, 3.0, 4.0, 1e-3], pa.float32()),
        "n": pa.array([1, -2, 3, 4, 5, 2147483647], pa.int32()),
        "u": pa.array([0, 1, 2, 3, 4, 4294967295], pa.uint32()),
        "b": pa.array([True, False, True, True, False, False]),
        "s": pa.array(["a", "b,c", "", "d", "e", "f"]),
    }
)
pq.write_table(ok, f"{d}/ok.parquet", row_group_size=3)
pq.write_table(pa.table({"k": pa.array([1, 2, 3, None, 5], pa.int64())}), f"{d}/null_int.parquet",
               row_group_size=2)
pq.write_table(
    pa.table({"day": pa.array([datetime.date(2026, 12, 15)], pa.date32())}), f"{d}/date.parquet"
)
pq.write_table(pa.table({"x": pa.array([1.0, 2.0], pa.float64())}), f"{d}/zstd.parquet",
               compression="zstd")
print("OK")
