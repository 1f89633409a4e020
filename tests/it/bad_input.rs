//! Bad input: typed errors or documented behaviour, never a panic.

use crate::harness::Loop;
use gravity_ft::config::CoreConfig;
use gravity_ft::instrument::{Instrument, Polarization};
use gravity_ft::rt::{Core, CoreError, Frame};

#[test]
fn wrong_p2vm_shape_is_an_error() {
    let mut inst = Instrument::ideal(6, Polarization::Combined, 1);
    inst.v2pm.truncate(5);
    let e = Core::new(CoreConfig::default(), &inst).unwrap_err();
    assert!(matches!(e, CoreError::Instrument(_)), "{e}");
    assert!(e.to_string().contains("V2PM"), "{e}");
}

#[test]
fn wrong_frame_size_is_an_error() {
    let inst = Instrument::ideal(6, Polarization::Combined, 1);
    let mut core = Core::new(CoreConfig::default(), &inst).unwrap();
    let pixels = vec![0.0f32; 10];
    let e = core
        .step(&Frame {
            time_s: 0.0,
            pixels: &pixels,
        })
        .unwrap_err();
    assert_eq!(
        e,
        CoreError::FrameSize {
            expected: 144,
            got: 10
        }
    );
}

#[test]
fn invalid_config_is_an_error() {
    let inst = Instrument::ideal(6, Polarization::Combined, 1);
    let mut cfg = CoreConfig::default();
    cfg.averaging.group_delay = 0;
    let e = Core::new(cfg, &inst).unwrap_err();
    assert!(e.to_string().contains("averaging.group_delay"), "{e}");
}

/// A NaN pixel is excluded: its channel is inverted without it, the baseline's S/N falls, and
/// nothing becomes NaN.
#[test]
fn nan_pixels_are_excluded_and_snr_falls() {
    let cfg = CoreConfig::default();
    let inst = Loop::noisy_instrument(7.0, 4.0);
    let mut clean = Loop::new(cfg.clone(), inst.clone(), 9, true);
    let mut dirty = Core::new(cfg, &inst).unwrap();
    // Region 21 (baseline 12) is rows 20..24 in the ESO order: poison its output A (row 20) in
    // every channel, and output C (row 21) in two channels.
    let mut snr_clean = 0.0;
    let mut snr_dirty = 0.0;
    for k in 0..2000 {
        let t = clean.time();
        let s = clean.step(&[0.0, 0.3, 0.1, -0.2], &[800.0; 4]);
        let mut px = clean.pixels.clone();
        for j in 0..6 {
            px[inst.pixel_index(20, j, 0)] = f32::NAN;
        }
        px[inst.pixel_index(21, 0, 0)] = f32::NAN;
        px[inst.pixel_index(21, 1, 0)] = f32::NAN;
        let d = dirty
            .step(&Frame {
                time_s: t,
                pixels: &px,
            })
            .unwrap();
        assert_eq!(d.excluded_pixels, 8);
        for x in d.phi.iter().chain(d.u.iter()).chain(d.flux.iter()) {
            assert!(x.is_finite(), "NaN leaked into the telemetry at DIT {k}");
        }
        if k > 100 {
            snr_clean += s.tm.snr[0];
            snr_dirty += d.snr[0];
        }
    }
    assert!(
        snr_dirty < 0.95 * snr_clean,
        "S/N of 12: {snr_dirty} vs {snr_clean}"
    );
    assert!(
        snr_dirty > 0.3 * snr_clean,
        "S/N of 12 fell too far: {snr_dirty} vs {snr_clean}"
    );
}

/// Saturated pixels (at or above `pixels.saturation_adu`) are excluded like NaN ones: the
/// frame's count says how many, the telemetry stays finite, and a core without a saturation
/// level keeps them.
#[test]
fn saturated_pixels_are_excluded() {
    let inst = Loop::noisy_instrument(7.0, 4.0);
    let mut sat_cfg = CoreConfig::default();
    sat_cfg.pixels.saturation_adu = Some(60000.0);
    let mut lp = Loop::new(CoreConfig::default(), inst.clone(), 9, true);
    let mut with_level = Core::new(sat_cfg, &inst).unwrap();
    let mut without = Core::new(CoreConfig::default(), &inst).unwrap();
    for k in 0..500 {
        let t = lp.time();
        lp.step(&[0.0, 0.3, 0.1, -0.2], &[800.0; 4]);
        let mut px = lp.pixels.clone();
        // Output C of region 21 saturated in three channels, one of them exactly at the level.
        px[inst.pixel_index(21, 0, 0)] = 65535.0;
        px[inst.pixel_index(21, 3, 0)] = 61000.0;
        px[inst.pixel_index(21, 5, 0)] = 60000.0;
        let f = Frame {
            time_s: t,
            pixels: &px,
        };
        let d = with_level.step(&f).unwrap();
        assert_eq!(d.excluded_pixels, 3, "DIT {k}");
        for x in d.phi.iter().chain(d.u.iter()).chain(d.flux.iter()) {
            assert!(x.is_finite(), "non-finite telemetry at DIT {k}");
        }
        assert_eq!(without.step(&f).unwrap().excluded_pixels, 0);
    }
}

/// A beam with no flux from the start: that telescope is lost, the other three track (rank 2),
/// commands stay finite.
#[test]
fn zero_flux_beam_is_lost_not_a_panic() {
    let mut cfg = CoreConfig::default();
    cfg.state_machine.target_rank = 2;
    let inst = Loop::noisy_instrument(7.0, 4.0);
    let mut lp = Loop::new(cfg, inst, 13, true);
    let mut last = None;
    for _ in 0..3000 {
        let s = lp.step(&[0.0, 0.5, 1.0, 1.5], &[800.0, 800.0, 0.0, 800.0]);
        for u in s.tm.u {
            assert!(u.is_finite());
        }
        last = Some(s.tm);
    }
    let tm = last.unwrap();
    assert!(tm.lost[2]);
    assert_eq!(tm.rank, 2);
    assert_eq!(tm.weights[1], 0.0);
    assert_eq!(tm.weights[3], 0.0);
    assert_eq!(tm.weights[5], 0.0);
    assert!(tm.weights[0] > 0.0 && tm.weights[2] > 0.0 && tm.weights[4] > 0.0);
    assert_eq!(tm.state, gravity_ft::rt::TrackState::Tracking);
}

/// `replay::check_instrument`: the sample's own P2VM fits the sample; one whose wavelengths,
/// region order, polarization, channel count or pixels per output differ is refused naming the
/// recording and what differs (the CLI test `replay_refuses_a_p2vm_of_another_layout` covers
/// the same through simulated recordings of other layouts).
#[test]
fn a_p2vm_that_does_not_describe_the_recording_is_refused() {
    use gravity_ft::calib::product::load_p2vm;
    use gravity_ft::io::fits::FitsRecording;
    use gravity_ft::io::Recording;
    use gravity_ft::replay::check_instrument;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let rec = FitsRecording::open(&root.join("testdata/sim/obs_at_good.fits")).unwrap();
    let inst = load_p2vm(&root.join("testdata/sim/p2vm.fits"))
        .unwrap()
        .instrument(None, rec.header().gain())
        .unwrap();
    check_instrument(&rec, &inst).unwrap();
    let refused = |change: &dyn Fn(&mut Instrument), says: &str| {
        let mut other = inst.clone();
        change(&mut other);
        let e = check_instrument(&rec, &other).unwrap_err().to_string();
        assert!(e.contains("obs_at_good.fits"), "{e}");
        assert!(e.contains(says), "{e}");
    };
    // A 1 % shift of one channel (the tolerance is 0.1 %).
    refused(
        &|i| i.wavelengths_m[2] *= 1.01,
        "OI_WAVELENGTH channel 2 is 2.1680 µm, the P2VM's 2.1897 µm",
    );
    refused(&|i| i.regions.swap(4, 5), "IMAGING_DETECTOR_FT region 5");
    refused(
        &|i| i.polarization = Polarization::Split,
        "polarization Combined, the P2VM is Split",
    );
    refused(
        &|i| {
            i.wavelengths_m.pop();
        },
        "6 spectral channels, the P2VM has 5",
    );
    refused(&|i| i.nx = 2, "1 pixels per output, the P2VM/dark 2");
}
