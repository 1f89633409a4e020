//! Benchmark of `Core::step` (issue: ≤ 2.5 µs per DIT single-threaded, combined polarization),
//! with the asymptotic and the time-varying Kalman phase-delay controller.
//!
//! Frames are pre-computed (noisy, fringes present, the loop tracking), so the benchmark measures
//! the core alone: estimators, projections, references, both controllers and the actuators.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use gravity_ft::config::CoreConfig;
use gravity_ft::geometry::pistons_to_opd;
use gravity_ft::instrument::{Instrument, Polarization};
use gravity_ft::rt::{Core, Frame};
use gravity_ft::sim::{add_noise, synthesize, Plant};
use num_complex::Complex64;
use rand::SeedableRng;
use std::hint::black_box;

fn frames(inst: &Instrument, n: usize) -> Vec<Vec<f32>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let vis = [Complex64::new(1.0, 0.0); 6];
    (0..n)
        .map(|k| {
            let p = [0.0, 0.2 * (k as f64 * 0.01).sin(), -0.3, 0.1];
            let mut px = vec![0.0f32; inst.npix()];
            synthesize(inst, 2.2, &pistons_to_opd(&p), &[800.0; 4], &vis, &mut px);
            add_noise(inst, 1.0, &mut rng, &mut px);
            px
        })
        .collect()
}

fn bench_mode(c: &mut Criterion, name: &str, pol: Polarization, cfg: CoreConfig) {
    let mut inst = Instrument::ideal(6, pol, 1);
    inst.gain_adu_per_e = 7.0;
    inst.background_var.iter_mut().for_each(|v| *v = 16.0);
    let fr = frames(&inst, 4096);
    let mut core = Core::new(cfg.clone(), &inst).unwrap();
    let mut plant = Plant::new(cfg.piezo.taps, cfg.offload.delay_dit, 2.2);
    // Warm up into TRACKING so every block runs.
    for (k, px) in fr.iter().enumerate() {
        let tm = core
            .step(&Frame {
                time_s: k as f64 / 909.0,
                pixels: px,
            })
            .unwrap();
        plant.apply_telemetry(&tm);
    }
    let mut k = 0usize;
    let mut group = c.benchmark_group("core_step");
    group.throughput(Throughput::Elements(1));
    group.bench_function(name, |b| {
        b.iter(|| {
            let px = &fr[k % fr.len()];
            let tm = core
                .step(&Frame {
                    time_s: (4096 + k) as f64 / 909.0,
                    pixels: black_box(px),
                })
                .unwrap();
            k += 1;
            black_box(tm.u)
        })
    });
    group.finish();
}

fn core_step(c: &mut Criterion) {
    bench_mode(
        c,
        "combined_6ch",
        Polarization::Combined,
        CoreConfig::default(),
    );
    bench_mode(c, "split_6ch", Polarization::Split, CoreConfig::default());
    // The time-varying Kalman controller (covariances propagated every DIT, `rt::pd`).
    let mut tv = CoreConfig::default();
    tv.pd.controller = gravity_ft::config::PdController::TimeVarying;
    bench_mode(c, "combined_6ch_time_varying", Polarization::Combined, tv);
}

criterion_group!(benches, core_step);
criterion_main!(benches);
