//! Benchmark of the streamed Parquet writer on rows shaped like replay's telemetry
//! (`cargo bench --bench table_writer --features parquet`): 151 columns — 9 integer or boolean,
//! 90 float32 (estimators, recorded OPDC), 52 float64 (time, commands) of which 28 hold values
//! that repeat as held commands do — given row-major in chunks of 1024 rows, the float32 columns
//! apart, as replay's writer thread gives them, for 4 row groups (65 536 rows, 72 s at 909 Hz).
//!
//! It measures `TableWriter::write_rows_split` and `finish`: transposition, encoding, compression and
//! the writes into the page cache (the file goes to the system's temporary directory).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use gravity_ft::io::columnar::{ColumnKind, ColumnSpec, TableFormat, TableWriter};
use rand::{Rng, SeedableRng};

const ROWS: usize = 4 * 16384;
const CHUNK: usize = 1024;

fn columns() -> Vec<ColumnSpec> {
    let mut c = vec![ColumnSpec::f64("time")];
    for n in [
        "frame",
        "science_frame",
        "state",
        "rank",
        "dropped",
        "excluded",
    ] {
        c.push(ColumnSpec::i64(n));
    }
    for n in ["psi_valid", "after_gap", "lost"] {
        c.push(ColumnSpec::bool(n));
    }
    c.extend((0..90).map(|j| ColumnSpec::f32(format!("estimator_{j}"))));
    c.extend((0..23).map(|j| ColumnSpec::f64(format!("command_{j}"))));
    c.extend((0..28).map(|j| ColumnSpec::f64(format!("held_{j}"))));
    c
}

/// Row-major values of `ROWS` rows for `columns()`: noise, and held values that change every
/// 64 rows.
fn rows(width: usize) -> Vec<f64> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut v = Vec::with_capacity(ROWS * width);
    for r in 0..ROWS {
        v.push(r as f64 / 909.0);
        v.extend([r as f64, (r / 455) as f64, 2.0, 3.0, 1.0, 0.0]);
        v.extend([1.0, 0.0, 0.0]);
        v.extend((0..90).map(|_| rng.random::<f64>()));
        v.extend((0..23).map(|_| rng.random::<f64>() * 10.0));
        v.extend((0..28).map(|j| ((r / 64) * 31 + j) as f64 * 0.25));
    }
    assert_eq!(v.len(), ROWS * width);
    v
}

fn bench(c: &mut Criterion) {
    let specs = columns();
    let values = rows(specs.len());
    let dir = std::env::temp_dir().join(format!("gravity-ft-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("telemetry.parquet");
    let mut g = c.benchmark_group("table_writer");
    g.throughput(Throughput::Elements(ROWS as u64));
    g.sample_size(20);
    // As replay gives them: the float32 columns' values apart, in single precision.
    let (mut doubles, mut singles) = (vec![], vec![]);
    for (k, &x) in values.iter().enumerate() {
        match specs[k % specs.len()].kind {
            ColumnKind::F32 => singles.push(x as f32),
            _ => doubles.push(x),
        }
    }
    let w32 = singles.len() / ROWS;
    let w64 = doubles.len() / ROWS;
    g.bench_function("telemetry_151_columns", |b| {
        b.iter(|| {
            let mut w =
                TableWriter::create(&path, TableFormat::Parquet, specs.clone(), true).unwrap();
            for (d, s) in doubles.chunks(CHUNK * w64).zip(singles.chunks(CHUNK * w32)) {
                w.write_rows_split(d, s).unwrap();
            }
            w.finish().unwrap();
        })
    });
    g.finish();
    std::fs::remove_dir_all(&dir).ok();
}

criterion_group!(benches, bench);
criterion_main!(benches);
