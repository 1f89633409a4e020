//! Start-up rules and snapshot/restore.

use crate::harness::{Loop, RandomWalk};
use gravity_ft::config::CoreConfig;
use gravity_ft::rt::{Core, CoreState, Frame, TrackState};
use std::f64::consts::PI;

/// Noise-only frames (no photons, σ_sky = 4 ADU): the core never reaches TRACKING and never
/// tracks a baseline, even while its windows fill.
#[test]
fn noise_only_never_tracks() {
    let cfg = CoreConfig::default();
    let inst = Loop::noisy_instrument(7.0, 4.0);
    let mut lp = Loop::new(cfg, inst, 3, true);
    let mut max_rank = 0;
    for _ in 0..909 * 10 {
        let s = lp.step(&[0.0; 4], &[0.0; 4]);
        assert_ne!(s.tm.state, TrackState::Tracking);
        max_rank = max_rank.max(s.tm.rank);
        for u in s.tm.u {
            assert!(u.is_finite());
        }
    }
    assert_eq!(max_rank, 0, "a baseline was tracked on noise");
}

/// Snapshot, then restore into a fresh core: the next 1000 DITs' commands are bit for bit
/// the same. The snapshot also survives a TOML round trip (the truth-file path).
#[test]
fn snapshot_restore_reproduces_commands_bit_for_bit() {
    let cfg = CoreConfig::default();
    let inst = Loop::noisy_instrument(7.0, 4.0);
    let mut lp = Loop::new(cfg.clone(), inst.clone(), 5, true);
    let mut atm = RandomWalk::new([0.0, 2.0, -1.0, 3.0], 0.01 / 2.2 * 2.0 * PI, 2);
    for _ in 0..3000 {
        lp.step(&atm.next(), &[500.0; 4]);
    }
    let snap = lp.core.snapshot();
    let text = toml::to_string(&snap).expect("serialise");
    let from_text: CoreState = toml::from_str(&text).expect("deserialise");
    assert_eq!(from_text, snap);
    // Record the next 1000 frames and the commands.
    let mut frames = vec![];
    let mut commands = vec![];
    for _ in 0..1000 {
        let t = lp.time();
        let s = lp.step(&atm.next(), &[500.0; 4]);
        frames.push((t, lp.pixels.clone()));
        commands.push(s.tm);
    }
    let mut fresh = Core::new(cfg, &inst).unwrap();
    fresh.restore(from_text).unwrap();
    for ((t, pixels), expect) in frames.iter().zip(&commands) {
        let tm = fresh.step(&Frame { time_s: *t, pixels }).unwrap();
        for b in 0..4 {
            assert_eq!(tm.u[b].to_bits(), expect.u[b].to_bits());
            assert_eq!(tm.piezo_volts[b].to_bits(), expect.piezo_volts[b].to_bits());
            assert_eq!(tm.dl_m[b].to_bits(), expect.dl_m[b].to_bits());
        }
        assert_eq!(tm.state, expect.state);
    }
    assert!(
        commands.iter().any(|t| t.u.iter().any(|u| *u != 0.0)),
        "commands were all zero"
    );
}
