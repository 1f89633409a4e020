//! Benchmark of `fit_atmosphere`: 6 baselines at 909 Hz in 40 s windows every 5 s. Criterion
//! times one window step (6 baselines × one 40 s window); a full hour is 713 such windows, which
//! `FIT_ATMOSPHERE_HOUR=1` runs once and prints.

use criterion::{criterion_group, criterion_main, Criterion};
use gravity_ft::geometry::N_BASE;
use gravity_ft::ident::atmosphere_fit::{fit_atmosphere, AtmosphereFitConfig};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::hint::black_box;

fn series(seconds: f64) -> (Vec<f64>, [Vec<f64>; N_BASE]) {
    let rate = 909.0;
    let n = (seconds * rate) as usize;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let time = (0..n).map(|k| k as f64 / rate).collect();
    let phases = std::array::from_fn(|_| {
        let (mut d, mut x) = (0.0, 0.0);
        (0..n)
            .map(|_| {
                let e: f64 = StandardNormal.sample(&mut rng);
                d = 0.95 * d + 0.01 * e;
                x += d;
                x
            })
            .collect()
    });
    (time, phases)
}

fn bench(c: &mut Criterion) {
    let cfg = AtmosphereFitConfig {
        noise_var: Some(0.01),
        ..Default::default()
    };
    if std::env::var_os("FIT_ATMOSPHERE_HOUR").is_some() {
        let (t, p) = series(3600.0);
        let t0 = std::time::Instant::now();
        let fit = fit_atmosphere(&t, &p, None, &cfg).unwrap();
        eprintln!(
            "1 h, 6 baselines, {} windows: {:.2} s",
            fit.n_windows,
            t0.elapsed().as_secs_f64()
        );
    }
    let (t, p) = series(40.0);
    let mut g = c.benchmark_group("fit_atmosphere");
    g.sample_size(10);
    g.bench_function("one_40s_window_6_baselines_909Hz", |b| {
        b.iter(|| fit_atmosphere(black_box(&t), black_box(&p), None, &cfg).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
