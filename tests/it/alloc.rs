//! `Core::step` does not allocate, nor do the two halves `Core::split` gives: a counting global
//! allocator, enabled per thread.

use gravity_ft::config::CoreConfig;
use gravity_ft::instrument::{Instrument, Polarization};
use gravity_ft::rt::{Core, Frame};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

pub struct Counting;

thread_local! {
    static ENABLED: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // try_with: the thread-locals may already be gone while a thread shuts down.
        let _ = ENABLED.try_with(|e| {
            if e.get() {
                let _ = COUNT.try_with(|c| c.set(c.get() + 1));
            }
        });
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn count_allocations(f: impl FnOnce()) -> u64 {
    COUNT.with(|c| c.set(0));
    ENABLED.with(|e| e.set(true));
    f();
    ENABLED.with(|e| e.set(false));
    COUNT.with(|c| c.get())
}

#[test]
fn core_step_is_allocation_free() {
    for pol in [Polarization::Combined, Polarization::Split] {
        let mut inst = Instrument::ideal(6, pol, 2);
        inst.gain_adu_per_e = 7.0;
        inst.background_var.iter_mut().for_each(|v| *v = 16.0);
        let mut core = Core::new(CoreConfig::default(), &inst).unwrap();
        let mut lp = crate::harness::Loop::new(CoreConfig::default(), inst.clone(), 1, true);
        // Frames with fringes, so that every block runs (tracking, search, PD, modulation).
        let frames: Vec<Vec<f32>> = (0..2000)
            .map(|_| {
                lp.step(&[0.0, 0.3, -0.2, 0.5], &[800.0; 4]);
                lp.pixels.clone()
            })
            .collect();
        let n = count_allocations(|| {
            for (k, px) in frames.iter().enumerate() {
                core.step(&Frame {
                    time_s: k as f64 / 909.0,
                    pixels: px,
                })
                .unwrap();
            }
        });
        assert_eq!(n, 0, "{pol:?}: {n} allocations in 2000 DITs");
        assert_eq!(core.track_state(), gravity_ft::rt::TrackState::Tracking);
    }
}

/// `Core::split` into the estimator and the controller (the pipeline of `replay`): the estimates
/// of every frame first, then the control half over them, give `Core::step`'s telemetry bit for
/// bit, through search, tracking and a telescope loss, and neither half allocates.
#[test]
fn split_halves_are_core_step_and_allocation_free() {
    for pol in [Polarization::Combined, Polarization::Split] {
        let mut inst = Instrument::ideal(6, pol, 2);
        inst.gain_adu_per_e = 7.0;
        inst.background_var.iter_mut().for_each(|v| *v = 16.0);
        let cfg = CoreConfig::default();
        let mut lp = crate::harness::Loop::new(cfg.clone(), inst.clone(), 3, true);
        let frames: Vec<Vec<f32>> = (0..3000)
            .map(|k| {
                // Beam 3 loses its flux for 0.5 s in the middle.
                let flux = if (1200..1650).contains(&k) {
                    [800.0, 800.0, 0.0, 800.0]
                } else {
                    [800.0; 4]
                };
                lp.step(&[0.0, 0.3, -0.2, 0.5], &flux);
                lp.pixels.clone()
            })
            .collect();
        let time = |k: usize| k as f64 / 909.0;
        let mut whole = Core::new(cfg.clone(), &inst).unwrap();
        let want: Vec<_> = frames
            .iter()
            .enumerate()
            .map(|(k, px)| {
                whole
                    .step(&Frame {
                        time_s: time(k),
                        pixels: px,
                    })
                    .unwrap()
            })
            .collect();
        let (mut estimator, mut controller) = Core::new(cfg, &inst).unwrap().split();
        let mut estimates = Vec::with_capacity(frames.len());
        let mut got = Vec::with_capacity(frames.len());
        let n = count_allocations(|| {
            for px in &frames {
                estimates.push(estimator.estimate(px).unwrap());
            }
            for (k, est) in estimates.iter().enumerate() {
                got.push(controller.control(time(k), est));
            }
        });
        assert_eq!(n, 0, "{pol:?}: {n} allocations in 3000 DITs");
        // Debug text, not `==`: −0.0 and +0.0 must differ too, and NaN equal itself.
        assert!(
            format!("{got:?}") == format!("{want:?}"),
            "{pol:?}: the halves differ from Core::step"
        );
        assert!(want.iter().any(|t| t.lost[2]) && want.iter().any(|t| t.rank == 3));
        // The last frame's coherent fluxes are the same too.
        assert_eq!(estimator.coherent_flux(), whole.coherent_flux());
        assert_eq!(estimator.channel_flux(), whole.channel_flux());
        // A frame of the wrong size is refused by the estimator.
        assert!(estimator.estimate(&frames[0][1..]).is_err());
    }
}
