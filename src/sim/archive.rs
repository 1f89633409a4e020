//! The plan of a simulated archive (`gravity-ft simulate archive`): nights of calibrations and
//! observations drawn from documented distributions, for the batch and the report (DESIGN.md
//! §11 "Batch", "Report"). Drawing is pure and seeded ([`plan_archive`]); writing the files is
//! the CLI's.
//!
//! Per night (`docs/simulator.md`, "Archive"):
//! - telescopes AT or UT (probability ½ each), the stations of [`stations`];
//! - the calibrations of each frame rate the night's observations use (DARK, FLAT 1–4, P2VM of
//!   the six pairs, WAVE, PIEZOTF), before the observations;
//! - a SKY next to the observations (before the first one, on its target and at its rate);
//! - observations: K magnitude U(4, 10) on ATs, U(6, 11.5) on UTs; the frame rate the instrument
//!   would choose for it ([`frame_rate_for`]); τ0 U(2, 10) ms; seeing U(0.5, 1.5)″; a binary
//!   with probability ¼ (separation U(1, 10) mas, position angle U(0, 360)°, flux ratio
//!   U(0.1, 1)), else a point source; RA within ±3 h of the local sidereal time at the start,
//!   Dec U(−75, +15)°; durations U(min, max) s; the preset `at-good` (ATs) or `ut-vibrations`
//!   (UTs) for everything else.
//!
//! With faults: two extra short observations in the first night, one to be truncated and one
//! to be corrupted after writing, and the last night without its calibrations.

use super::scenario::{stations, ObjectInfo, Scenario, SimConfig, Target, TelescopeKind};
use crate::io::UtcTime;
use crate::sensitivity::{SensitivityParams, Telescope};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// The expected S/N per baseline per DIT (the closed form of [`crate::sensitivity`]) above
/// which a frame rate is fast enough: twice the core's default group-delay threshold
/// (`snr_gd = 2`), a margin for the visibility and injection losses the closed form does not
/// count. The instrument takes the fastest of 909, 303 and 97 Hz that reaches it (97 Hz when
/// none does).
pub const RATE_SNR_THRESHOLD: f64 = 4.0;

/// The frame rates of the GRAVITY fringe tracker, fastest first (Hz).
pub const FRAME_RATES_HZ: [f64; 3] = [909.0, 303.0, 97.0];

fn sensitivity_telescope(kind: TelescopeKind) -> Telescope {
    match kind {
        TelescopeKind::UT => Telescope::Ut,
        TelescopeKind::AT => Telescope::At,
    }
}

/// Expected S/N per baseline per DIT of a K magnitude at a frame rate (1 % throughput,
/// σ_sky of the rate; Eq. "eq:varPhi" through [`crate::sensitivity`]).
pub fn expected_snr(kind: TelescopeKind, kmag: f64, rate_hz: f64) -> f64 {
    let p = SensitivityParams::new(sensitivity_telescope(kind), rate_hz);
    let photons = p.photon_rate_k0() * 10f64.powf(-0.4 * kmag) / rate_hz;
    p.noise().snr(photons)
}

/// The frame rate the instrument chooses for a K magnitude: the fastest of
/// [`FRAME_RATES_HZ`] whose expected S/N per DIT is at least [`RATE_SNR_THRESHOLD`].
pub fn frame_rate_for(kind: TelescopeKind, kmag: f64) -> f64 {
    FRAME_RATES_HZ
        .into_iter()
        .find(|&r| expected_snr(kind, kmag, r) >= RATE_SNR_THRESHOLD)
        .unwrap_or(97.0)
}

/// The K magnitudes at which the chosen rate drops from 909 to 303 Hz and from 303 to 97 Hz
/// (where the expected S/N per DIT equals [`RATE_SNR_THRESHOLD`]).
pub fn rate_thresholds(kind: TelescopeKind) -> [f64; 2] {
    let k = |rate: f64| {
        let p = SensitivityParams::new(sensitivity_telescope(kind), rate);
        crate::sensitivity::k_for_snr(RATE_SNR_THRESHOLD, &p).unwrap_or(f64::NAN)
    };
    [k(909.0), k(303.0)]
}

/// The K-magnitude range drawn for a telescope kind (uniform).
pub fn kmag_range(kind: TelescopeKind) -> (f64, f64) {
    match kind {
        TelescopeKind::AT => (4.0, 10.0),
        TelescopeKind::UT => (6.0, 11.5),
    }
}

/// τ0 range drawn for observations (ms, uniform).
pub const TAU0_RANGE_MS: (f64, f64) = (2.0, 10.0);
/// Seeing range drawn for observations (arcsec, uniform).
pub const SEEING_RANGE_ARCSEC: (f64, f64) = (0.5, 1.5);
/// Probability that an observation's target is a binary.
pub const BINARY_PROBABILITY: f64 = 0.25;

/// What to put in an archive.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ArchiveOptions {
    /// Nights.
    pub nights: usize,
    /// Observations (OBJECT) per night.
    pub observations_per_night: usize,
    /// Duration of a dark or flat (s).
    pub calibration_duration_s: f64,
    /// Duration of a P2VM scan, a WAVE and a PIEZOTF (s); a P2VM scan's period is 2 s. A
    /// PIEZOTF below 909 Hz is longer by 909/rate (the same number of frames).
    pub scan_duration_s: f64,
    /// Duration of the SKY (s).
    pub sky_duration_s: f64,
    /// Observation durations, drawn uniformly in [min, max] (s).
    pub observation_duration_s: (f64, f64),
    /// Add the faults (a truncated file, a corrupt file, a night without calibrations).
    pub faults: bool,
    /// Start of the first night's calibrations; each later night starts a day later.
    pub first_start: UtcTime,
    /// Time from the first calibration to the first observation of a night (s).
    pub observations_after_s: f64,
}

impl Default for ArchiveOptions {
    /// Two nights, two observations of 2–3 s each, calibrations of 1 s (dark, flats) and 2 s
    /// (scans), calibrations from 21:00 UTC and observations from 01:00 UTC.
    fn default() -> Self {
        ArchiveOptions {
            nights: 2,
            observations_per_night: 2,
            calibration_duration_s: 1.0,
            scan_duration_s: 2.0,
            sky_duration_s: 1.0,
            observation_duration_s: (2.0, 3.0),
            faults: false,
            // 2026-12-13T21:00:00 UTC (18:00 at Paranal): afternoon calibrations.
            first_start: UtcTime::DEFAULT_START.plus_seconds(-3.0 * 3600.0),
            observations_after_s: 4.0 * 3600.0,
        }
    }
}

/// A damage done to a written file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Fault {
    /// Cut to half its length.
    Truncated,
    /// Its first half kept, the rest replaced by garbage bytes.
    Corrupt,
}

/// One exposure of the plan.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExposurePlan {
    /// The scenario to run.
    #[serde(skip)]
    pub scenario: Scenario,
    /// Index within its night.
    pub index: usize,
    /// `DARK`, `FLAT 2`, `P2VM 13`, `WAVE`, `PIEZOTF`, `SKY`, `OBJECT`.
    pub label: String,
    /// `ESO DPR TYPE` as written (e.g. `OBJECT,SINGLE`).
    pub dpr_type: String,
    /// Acquisition start (`ESO PCR ACQ START`, ISO).
    pub start: String,
    /// Acquisition start, ns since the Unix epoch (the night log's `start_ns`).
    pub start_ns: i64,
    /// MJD of the start (`MJD-OBS`).
    pub mjd_obs: f64,
    /// Recorded duration (s).
    pub duration_s: f64,
    /// Frame rate (Hz).
    pub rate_hz: f64,
    /// Preset of an observation or a sky (`at-good`, `ut-vibrations`).
    pub preset: Option<String>,
    /// K magnitude (observations and sky).
    pub kmag: Option<f64>,
    /// Expected S/N per DIT at that magnitude and rate.
    pub expected_snr: Option<f64>,
    /// The object's structure (observations).
    pub target: Option<Target>,
    /// The object's name and coordinates (observations and sky).
    pub object: Option<ObjectInfo>,
    /// τ0 (ms), observations and sky.
    pub tau0_ms: Option<f64>,
    /// Seeing (arcsec), observations and sky.
    pub seeing_arcsec: Option<f64>,
    /// Seed of the noise and turbulence.
    pub seed: u64,
    /// The damage to do to its file, if any.
    pub fault: Option<Fault>,
}

impl ExposurePlan {
    /// Its acquisition start.
    pub fn start_time(&self) -> UtcTime {
        UtcTime(self.start_ns)
    }

    /// The simulation parameters of this exposure on telescopes `kind`.
    pub fn sim_config(&self, kind: TelescopeKind) -> SimConfig {
        let mut c = self
            .preset
            .as_deref()
            .and_then(SimConfig::preset)
            .unwrap_or_default();
        c.telescope = kind;
        c.rate_hz = self.rate_hz;
        c.core.rate_hz = self.rate_hz;
        c.duration_s = self.duration_s;
        if let Some(k) = self.kmag {
            c.kmag = Some(k);
        }
        if let Some(t) = &self.target {
            c.target = t.clone();
        }
        if let Some(o) = &self.object {
            c.object = o.clone();
        }
        if let Some(t) = self.tau0_ms {
            c.turbulence.tau0_ms = t;
        }
        if let Some(s) = self.seeing_arcsec {
            c.seeing_arcsec = s;
        }
        c
    }
}

/// One night of the plan.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NightPlan {
    /// The night's name (`YYYY-MM-DD`, the date of its evening: DATE-OBS − 12 h).
    pub name: String,
    /// Telescopes.
    pub telescope: TelescopeKind,
    /// Station names (telescopes 1–4).
    pub stations: Vec<String>,
    /// The night has no calibrations (a fault).
    pub calibrations_missing: bool,
    /// Exposures in time order.
    pub exposures: Vec<ExposurePlan>,
}

/// A whole archive.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ArchivePlan {
    /// The seed it was drawn with.
    pub seed: u64,
    /// The options.
    pub options: ArchiveOptions,
    /// [`RATE_SNR_THRESHOLD`].
    pub rate_snr_threshold: f64,
    /// Nights in time order.
    pub nights: Vec<NightPlan>,
}

fn uniform(rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

/// The calibration scenarios of one set, in the order they are taken.
pub fn calibration_scenarios() -> Vec<Scenario> {
    let mut v = vec![Scenario::Dark];
    v.extend((1..=4).map(Scenario::Flat));
    for (i, j) in crate::geometry::BASELINES {
        v.push(Scenario::P2vm(i + 1, j + 1));
    }
    v.push(Scenario::Wave);
    v.push(Scenario::Piezotf);
    v
}

fn label(sc: Scenario) -> String {
    match sc {
        Scenario::Flat(b) => format!("FLAT {b}"),
        Scenario::P2vm(i, j) => format!("P2VM {i}{j}"),
        s => s.dpr_type().as_str().to_string(),
    }
}

/// An observation drawn before it is placed in time.
struct Drawn {
    kmag: f64,
    rate: f64,
    tau0: f64,
    seeing: f64,
    target: Target,
    ra_offset_h: f64,
    dec: f64,
    duration: f64,
    fault: Option<Fault>,
}

/// Draw the plan of an archive (pure: the same options and seed give the same plan).
pub fn plan_archive(opts: &ArchiveOptions, seed: u64) -> ArchivePlan {
    let mut nights = Vec::with_capacity(opts.nights);
    for n in 0..opts.nights {
        // One stream per night: a night's draws do not depend on the others (nor on the faults
        // added to the first night, drawn after its observations).
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xa2c4_1e5e);
        rng.set_stream(n as u64);
        let kind = if rng.random_bool(0.5) {
            TelescopeKind::AT
        } else {
            TelescopeKind::UT
        };
        let mut drawn: Vec<Drawn> = (0..opts.observations_per_night)
            .map(|_| {
                let kmag = uniform(&mut rng, kmag_range(kind));
                let binary = rng.random_bool(BINARY_PROBABILITY);
                let target = if binary {
                    Target::Binary {
                        separation_mas: uniform(&mut rng, (1.0, 10.0)),
                        position_angle_deg: uniform(&mut rng, (0.0, 360.0)),
                        flux_ratio: uniform(&mut rng, (0.1, 1.0)),
                    }
                } else {
                    Target::Point
                };
                Drawn {
                    kmag,
                    rate: frame_rate_for(kind, kmag),
                    tau0: uniform(&mut rng, TAU0_RANGE_MS),
                    seeing: uniform(&mut rng, SEEING_RANGE_ARCSEC),
                    target,
                    ra_offset_h: uniform(&mut rng, (-3.0, 3.0)),
                    dec: uniform(&mut rng, (-75.0, 15.0)),
                    duration: uniform(&mut rng, opts.observation_duration_s),
                    fault: None,
                }
            })
            .collect();
        if opts.faults && n == 0 {
            for fault in [Fault::Truncated, Fault::Corrupt] {
                let kmag = uniform(&mut rng, kmag_range(kind));
                drawn.push(Drawn {
                    kmag,
                    rate: frame_rate_for(kind, kmag),
                    tau0: uniform(&mut rng, TAU0_RANGE_MS),
                    seeing: uniform(&mut rng, SEEING_RANGE_ARCSEC),
                    target: Target::Point,
                    ra_offset_h: uniform(&mut rng, (-3.0, 3.0)),
                    dec: uniform(&mut rng, (-75.0, 15.0)),
                    duration: opts.observation_duration_s.0.min(1.0),
                    fault: Some(fault),
                });
            }
        }
        let calibrations_missing = opts.faults && n + 1 == opts.nights;
        let night_start = opts.first_start.plus_seconds(86_400.0 * n as f64);
        let preset = match kind {
            TelescopeKind::AT => "at-good",
            TelescopeKind::UT => "ut-vibrations",
        };
        let mut exposures: Vec<ExposurePlan> = vec![];
        let mut t = night_start;
        let push = |exposures: &mut Vec<ExposurePlan>,
                    t: &mut UtcTime,
                    sc: Scenario,
                    mut e: ExposurePlan| {
            let index = exposures.len();
            e.scenario = sc;
            e.index = index;
            e.label = label(sc);
            e.dpr_type = sc.dpr_type_keyword().to_string();
            e.start = t.iso_us();
            e.start_ns = t.ns();
            e.mjd_obs = t.mjd();
            e.seed = seed
                .wrapping_mul(1_000_003)
                .wrapping_add((n as u64) << 20)
                .wrapping_add(index as u64);
            let warmup = if sc == Scenario::Observation {
                SimConfig::default().warmup_s
            } else {
                0.0
            };
            // 30 s between exposures (read-out, preset of the next template).
            *t = t.plus_seconds(warmup + e.duration_s + 30.0).round_ms();
            exposures.push(e);
        };
        let blank = |duration_s: f64, rate_hz: f64| ExposurePlan {
            scenario: Scenario::Dark,
            index: 0,
            label: String::new(),
            dpr_type: String::new(),
            start: String::new(),
            start_ns: 0,
            mjd_obs: 0.0,
            duration_s,
            rate_hz,
            preset: None,
            kmag: None,
            expected_snr: None,
            target: None,
            object: None,
            tau0_ms: None,
            seeing_arcsec: None,
            seed: 0,
            fault: None,
        };
        if !calibrations_missing {
            let mut rates: Vec<f64> = drawn.iter().map(|d| d.rate).collect();
            rates.sort_by(|a, b| b.total_cmp(a));
            rates.dedup();
            for rate in rates {
                for sc in calibration_scenarios() {
                    let d = match sc {
                        Scenario::Dark | Scenario::Flat(_) => opts.calibration_duration_s,
                        // As many frames as at 909 Hz: identify-piezo's 201-sample high-pass
                        // and 20 unknowns need ≥ 401 samples, which 2 s at 97 Hz (194) lack.
                        Scenario::Piezotf => opts.scan_duration_s * (909.0 / rate).max(1.0),
                        _ => opts.scan_duration_s,
                    };
                    push(&mut exposures, &mut t, sc, blank(d, rate));
                }
            }
        }
        t = t.max(night_start.plus_seconds(opts.observations_after_s));
        for (k, d) in drawn.iter().enumerate() {
            let ra = (super::scenario::paranal_lst_s(t) / 240.0 + 15.0 * d.ra_offset_h)
                .rem_euclid(360.0);
            let object = ObjectInfo {
                name: format!("SIM-{}-{:02}", night_start.night(), k + 1),
                ra_deg: (ra * 1e4).round() / 1e4,
                dec_deg: (d.dec * 1e4).round() / 1e4,
            };
            let on_sky = |duration: f64| ExposurePlan {
                preset: Some(preset.to_string()),
                kmag: Some(d.kmag),
                expected_snr: Some(expected_snr(kind, d.kmag, d.rate)),
                object: Some(object.clone()),
                tau0_ms: Some(d.tau0),
                seeing_arcsec: Some(d.seeing),
                ..blank(duration, d.rate)
            };
            if k == 0 {
                push(
                    &mut exposures,
                    &mut t,
                    Scenario::Sky,
                    on_sky(opts.sky_duration_s),
                );
            }
            let mut e = on_sky(d.duration);
            e.target = Some(d.target.clone());
            e.fault = d.fault;
            push(&mut exposures, &mut t, Scenario::Observation, e);
        }
        nights.push(NightPlan {
            name: night_start.night(),
            telescope: kind,
            stations: stations(kind).iter().map(|s| s.to_string()).collect(),
            calibrations_missing,
            exposures,
        });
    }
    ArchivePlan {
        seed,
        options: opts.clone(),
        rate_snr_threshold: RATE_SNR_THRESHOLD,
        nights,
    }
}

/// Bytes kept at the start of a corrupt file: inside the first FITS header (or just after the
/// MCAP magic and header record), so that the file starts like a valid one.
pub const CORRUPT_KEEP_BYTES: u64 = 4096;

/// Damage a finished file as `fault` says: [`Fault::Truncated`] cuts it to half its length;
/// [`Fault::Corrupt`] keeps its first [`CORRUPT_KEEP_BYTES`] (at most half the file) and
/// replaces the rest by pseudo-random bytes drawn from `seed` (the length is unchanged).
pub fn apply_fault(path: &std::path::Path, fault: Fault, seed: u64) -> std::io::Result<()> {
    let len = std::fs::metadata(path)?.len();
    match fault {
        Fault::Truncated => std::fs::OpenOptions::new()
            .write(true)
            .open(path)?
            .set_len(len / 2),
        Fault::Corrupt => {
            let mut bytes = std::fs::read(path)?;
            let keep = CORRUPT_KEEP_BYTES.min(len / 2) as usize;
            ChaCha8Rng::seed_from_u64(seed).fill_bytes(&mut bytes[keep..]);
            std::fs::write(path, &bytes)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_follow_the_magnitude_rule() {
        for kind in [TelescopeKind::AT, TelescopeKind::UT] {
            let [k909, k303] = rate_thresholds(kind);
            assert!(k909 < k303, "{kind:?}: {k909} {k303}");
            assert_eq!(frame_rate_for(kind, k909 - 0.01), 909.0);
            assert_eq!(frame_rate_for(kind, k909 + 0.01), 303.0);
            assert_eq!(frame_rate_for(kind, k303 - 0.01), 303.0);
            assert_eq!(frame_rate_for(kind, k303 + 0.01), 97.0);
            assert_eq!(frame_rate_for(kind, 25.0), 97.0);
            // The first switch falls inside the drawn range of both kinds; the second inside
            // the ATs' only (UTs stay at 303 Hz or faster down to K = 11.5).
            let (lo, hi) = kmag_range(kind);
            assert!(lo < k909 && k909 < hi, "{kind:?}: {k909}");
            assert_eq!(k303 < hi, kind == TelescopeKind::AT, "{kind:?}: {k303}");
        }
    }
}
