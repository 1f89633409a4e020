//! Benchmark of `simulate` at 909 Hz (issue: ≥ 100 000 DIT/s on this machine): the whole
//! closed loop — disturbances, frame synthesis with smearing, noise, `Core::step`, plant — into
//! a sink that drops the frames (file writing is measured by the I/O benchmarks).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use gravity_ft::io::{FrameBlock, IoError};
use gravity_ft::sim::scenario::{run, FrameSink, Scenario, SimConfig};

struct Discard;

impl FrameSink for Discard {
    fn frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        std::hint::black_box(block.pix.len());
        Ok(())
    }
}

fn simulate(c: &mut Criterion) {
    let mut cfg = SimConfig::preset("at-good").unwrap();
    cfg.duration_s = 2.0;
    cfg.warmup_s = 0.0;
    let n = (cfg.duration_s * cfg.rate_hz).round() as u64;
    let mut group = c.benchmark_group("simulate");
    group.throughput(Throughput::Elements(n));
    group.sample_size(20);
    group.bench_function("observation_909hz_combined", |b| {
        b.iter(|| {
            run(
                Scenario::Observation,
                &cfg,
                1,
                1,
                &mut Discard,
                &mut |_, _| {},
            )
            .unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, simulate);
criterion_main!(benches);
