//! Closed-loop re-run of an exposure on its reconstructed disturbance, with another phase-delay
//! controller: the residual it would have reached (`replay --controller`, DESIGN.md §4 end; the
//! paper's suggested improvement, Sect. "Have we reached the ultimate accuracy?").
//!
//! What runs, DIT by DIT, for the whole exposure:
//!
//! 1. **Disturbance.** The pseudo-open-loop OPD (Eq. "eq:atm", DESIGN.md §5, µm per baseline) is
//!    turned into telescope pistons by least squares, `P = M† POL` (DESIGN.md §3). The part of the
//!    POL that is not closure-consistent, `POL − M M† POL`, cannot be produced by pistons; its RMS
//!    per baseline is reported ([`RerunResult::closure_rms_nm`]). Missing samples (NaN) hold the
//!    last value (leading ones the first valid value) and are counted.
//! 2. **Plant.** The simulator's [`Plant`]: the configured piezo FIR taps (Table "tb:gain") and the
//!    delay lines with their pure delay (DESIGN.md §4 item 12, §10), fed with the core's commands.
//! 3. **Frames.** [`synthesize_frame`] through the instrument's V2PM, from the pistons plus the
//!    actuators, with the OPD smearing of the simulator, a point source (`V = 1`; the
//!    instrumental contrast is in the V2PM), the measured flux of each beam converted to photons
//!    with the detector gain (`F_ADU / γ`, the P2VM's flux unit; negative estimates count as 0),
//!    then [`add_noise`] (photon noise with the configured excess factor F², background and read
//!    noise of the instrument), all from `seed`.
//! 4. **Core.** [`Core::step`] from its initial state (SEARCHING): the first seconds are
//!    acquisition, and the DITs before the first TRACKING are excluded from every statistic.
//!
//! Statistics, per baseline, over the DITs from the first TRACKING to the end in which the core
//! is in TRACKING and the baseline has a weight (`w > 0`, DESIGN.md §5 "tracking ratio"):
//!
//! - the residual of `tests/it/harness.rs`: true OPD minus the set point the phase-delay loop
//!   converges to, `OPD − M(u_mod + u_search) − Ref_Φ` (Sect. "sec:kalCommand"; `u_GD` is a
//!   multiple of 2π), wrapped to `[−π, π)`; its RMS in nm is [`RerunResult::rms_nm`] — the truth
//!   of the re-run, with no measurement noise in it;
//! - the same residual as the fringe tracker measures it, `Φ − M(u_mod + u_search) − Ref_Φ`,
//!   whose RMS ([`RerunResult::rms_nm_measured`]) includes the measurement noise, and that RMS
//!   with the noise subtracted, `√(RMS² − (λ0/2π)²⟨Var Φ⟩)` (DESIGN.md §8): the figure to compare
//!   with the noise-subtracted residual tables of the recorded exposure, and with `rms_nm`.
//!
//! The controllers ([`Controller`]): the replay's own configuration; or an AR(30) model fitted
//! on this exposure's POL (`fit-atmosphere`) with its asymptotic Kalman gain; or the same model in
//! the time-varying Kalman filter of [`crate::rt::pd`]. The model controllers solve
//! [`kalman_gain_ar`] with `σ_w²` = the median Var Φ that the core measured in the re-run with the
//! default controller (same frames' noise model, tracked DITs; the residual tables' bounded
//! [`LogHistogram`], over 1e-10..1e4 rad², keeps the memory flat), so [`rerun_all`] runs the default first and reuses it.
//!
//! Memory does not grow with the exposure: the input slices are read in place, the re-run keeps
//! one frame of pixels and running sums.

use crate::analysis::residuals::LogHistogram;
use crate::config::{CoreConfig, PdController, AR_ORDER};
use crate::geometry::{opd_to_pistons, pistons_to_opd, wrap, BASELINE_NAMES, N_BASE, N_TEL};
use crate::ident::riccati::{kalman_gain_ar, RiccatiError};
use crate::instrument::Instrument;
use crate::rt::{Core, CoreError, Frame, TrackState};
use crate::sim::{add_noise, synthesize_frame, Plant};
use num_complex::Complex64;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// What the re-run needs from a replay. The slices are read, never copied.
#[derive(Debug, Clone, Copy)]
pub struct RerunInput<'a> {
    /// POL OPD per DIT and baseline (µm), NaN where unavailable.
    pub pol_um: &'a [[f64; N_BASE]],
    /// Measured flux per beam per DIT (ADU, the core's telemetry `flux`), NaN where unavailable.
    pub flux: &'a [[f64; N_TEL]],
    /// Time of each DIT since the acquisition start (s).
    pub time_s: &'a [f64],
    /// The instrument (V2PM, background, gain) of the replay.
    pub instrument: &'a Instrument,
    /// The replay's core configuration (piezo taps, rates, thresholds, PD model…).
    pub config: &'a CoreConfig,
    /// Seed of the photon and detector noise.
    pub seed: u64,
}

/// The phase-delay controller of a re-run.
#[derive(Debug, Clone, PartialEq)]
pub enum Controller {
    /// The replay's configuration as it is.
    Default,
    /// An AR(30) model fitted on this exposure's POL, with its asymptotic Kalman gain.
    RecordedModel {
        /// First rows `v_1..v_30`, one per baseline.
        v: Vec<Vec<f64>>,
        /// AR innovation variance σ_v² per baseline (rad²).
        sigma_v2: Vec<f64>,
    },
    /// The same model in the time-varying Kalman filter (covariance propagated every DIT).
    TimeVaryingKalman {
        /// First rows `v_1..v_30`, one per baseline.
        v: Vec<Vec<f64>>,
        /// AR innovation variance σ_v² per baseline (rad²).
        sigma_v2: Vec<f64>,
    },
}

impl Controller {
    /// The names of `replay --controller`, in the order of the variants.
    pub const NAMES: [&'static str; 3] = ["default", "recorded-model", "time-varying-kalman"];

    /// The name of `replay --controller`.
    pub fn name(&self) -> &'static str {
        match self {
            Controller::Default => Self::NAMES[0],
            Controller::RecordedModel { .. } => Self::NAMES[1],
            Controller::TimeVaryingKalman { .. } => Self::NAMES[2],
        }
    }
}

/// The residual a controller reaches on the re-run disturbance.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RerunResult {
    /// [`Controller::name`].
    pub controller: String,
    /// RMS of the true residual (nm) per baseline over its tracked DITs (NaN if none).
    pub rms_nm: [f64; N_BASE],
    /// RMS of the measured residual with the measurement noise subtracted (nm).
    pub rms_nm_noise_subtracted: [f64; N_BASE],
    /// Fraction of the DITs from the first TRACKING on in which the baseline was tracked.
    pub tracking_ratio: [f64; N_BASE],
    /// DITs re-run (the input length).
    pub n_dit: usize,
    /// RMS of the measured residual (nm), measurement noise included.
    pub rms_nm_measured: [f64; N_BASE],
    /// Mean measured Var Φ (rad²) over the tracked DITs.
    pub mean_var_phi: [f64; N_BASE],
    /// Median measured Var Φ (rad²) over the tracked DITs.
    pub median_var_phi: [f64; N_BASE],
    /// The Σ_w (rad²) of the controller's Riccati equation: the configuration's for
    /// [`Controller::Default`], the default re-run's median Var Φ for the model controllers.
    pub sigma_w2: [f64; N_BASE],
    /// DITs before the first TRACKING (acquisition), excluded from the statistics.
    pub acquisition_dits: usize,
    /// RMS (nm) of the closure-inconsistent part of the POL, `POL − M M† POL`, over all DITs.
    pub closure_rms_nm: [f64; N_BASE],
    /// POL samples that were NaN and held, per baseline.
    pub filled_pol: [usize; N_BASE],
    /// Flux samples (DIT × beam) that were NaN and held.
    pub filled_flux: usize,
}

/// Why a re-run cannot be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RerunError {
    /// No DIT to re-run.
    #[error("re-run input: no DIT")]
    Empty,
    /// The input series have different lengths.
    #[error("re-run input: pol_um has {pol} DITs, flux {flux}, time_s {time}")]
    Lengths {
        /// POL rows.
        pol: usize,
        /// Flux rows.
        flux: usize,
        /// Times.
        time: usize,
    },
    /// A series has no usable value at all.
    #[error("re-run input: {what} has no finite value")]
    NoFiniteValue {
        /// Which series (`pol_um[12]`, `flux[2]`, `time_s`).
        what: String,
    },
    /// A model controller's rows have the wrong shape or values.
    #[error("controller {controller}: {what}")]
    Model {
        /// Controller name.
        controller: &'static str,
        /// What is wrong.
        what: String,
    },
    /// The Riccati equation of a fitted model has no usable solution.
    #[error("controller {controller}, baseline {baseline}: {source}")]
    Riccati {
        /// Controller name.
        controller: &'static str,
        /// Baseline name.
        baseline: &'static str,
        /// The solver's error.
        source: RiccatiError,
    },
    /// The core refused the configuration or a frame.
    #[error("controller {controller}: {source}")]
    Core {
        /// Controller name.
        controller: &'static str,
        /// The core's error.
        source: CoreError,
    },
    /// The core never reached TRACKING: there is nothing to measure.
    #[error("controller {controller}: the core never reached TRACKING in {n_dit} DITs")]
    NeverTracked {
        /// Controller name.
        controller: &'static str,
        /// DITs re-run.
        n_dit: usize,
    },
    /// The default re-run tracked no DIT on a baseline, so its Var Φ has no median for the model
    /// controllers' Riccati equation.
    #[error("baseline {baseline}: no tracked DIT in the default re-run, no median Var Φ for the fitted model")]
    NoNoiseEstimate {
        /// Baseline name.
        baseline: &'static str,
    },
}

/// Re-run one controller. A model controller first re-runs the default (for its `σ_w²`); use
/// [`rerun_all`] to compare several without repeating it.
pub fn rerun(input: &RerunInput, controller: &Controller) -> Result<RerunResult, RerunError> {
    let mut all = rerun_all(input, std::slice::from_ref(controller))?;
    Ok(all.remove(0))
}

/// Re-run several controllers on the same disturbance, frames noise seed and instrument; the
/// default re-run is made once (if any controller needs it) and shared. Results in the order of
/// `controllers`.
pub fn rerun_all(
    input: &RerunInput,
    controllers: &[Controller],
) -> Result<Vec<RerunResult>, RerunError> {
    let prepared = Prepared::new(input)?;
    for c in controllers {
        check_model(c)?;
    }
    if controllers.is_empty() {
        return Ok(vec![]);
    }
    let default = run_loop(input, &prepared, &default_config(input.config), "default")?;
    let mut out = Vec::with_capacity(controllers.len());
    for c in controllers {
        let res = match c {
            Controller::Default => default.clone(),
            Controller::RecordedModel { v, sigma_v2 }
            | Controller::TimeVaryingKalman { v, sigma_v2 } => {
                let d = &default;
                let mut sigma_w2 = [0.0; N_BASE];
                for b in 0..N_BASE {
                    let m = d.median_var_phi[b];
                    if !(m.is_finite() && m > 0.0) {
                        return Err(RerunError::NoNoiseEstimate {
                            baseline: BASELINE_NAMES[b],
                        });
                    }
                    sigma_w2[b] = m;
                }
                let kind = match c {
                    Controller::TimeVaryingKalman { .. } => PdController::TimeVarying,
                    _ => PdController::Asymptotic,
                };
                let cfg = model_config(input.config, c.name(), v, sigma_v2, &sigma_w2, kind)?;
                run_loop(input, &prepared, &cfg, c.name())?
            }
        };
        out.push(res);
    }
    Ok(out)
}

/// The replay's configuration, started in SEARCHING (the re-run begins with the acquisition).
fn default_config(config: &CoreConfig) -> CoreConfig {
    let mut cfg = config.clone();
    cfg.state_machine.start_searching = true;
    cfg
}

fn check_model(c: &Controller) -> Result<(), RerunError> {
    let (v, sigma_v2) = match c {
        Controller::Default => return Ok(()),
        Controller::RecordedModel { v, sigma_v2 }
        | Controller::TimeVaryingKalman { v, sigma_v2 } => (v, sigma_v2),
    };
    let bad = |what: String| RerunError::Model {
        controller: c.name(),
        what,
    };
    if v.len() != N_BASE {
        return Err(bad(format!(
            "v has {} rows, needs one per baseline (6)",
            v.len()
        )));
    }
    for (b, row) in v.iter().enumerate() {
        if row.len() != AR_ORDER {
            return Err(bad(format!(
                "v[{}] has {} values, needs {AR_ORDER}",
                BASELINE_NAMES[b],
                row.len()
            )));
        }
        if row.iter().any(|x| !x.is_finite()) {
            return Err(bad(format!(
                "v[{}] has a non-finite value",
                BASELINE_NAMES[b]
            )));
        }
    }
    if sigma_v2.len() != N_BASE {
        return Err(bad(format!(
            "sigma_v2 has {} values, needs one per baseline (6)",
            sigma_v2.len()
        )));
    }
    for (b, &s) in sigma_v2.iter().enumerate() {
        if !(s.is_finite() && s > 0.0) {
            return Err(bad(format!(
                "sigma_v2[{}] = {s} must be finite and > 0",
                BASELINE_NAMES[b]
            )));
        }
    }
    Ok(())
}

/// The replay's configuration with a fitted model and its Riccati gain (checked here so that
/// the error names the controller and baseline).
fn model_config(
    config: &CoreConfig,
    name: &'static str,
    v: &[Vec<f64>],
    sigma_v2: &[f64],
    sigma_w2: &[f64; N_BASE],
    kind: PdController,
) -> Result<CoreConfig, RerunError> {
    for b in 0..N_BASE {
        kalman_gain_ar(&v[b], sigma_v2[b], sigma_w2[b]).map_err(|source| RerunError::Riccati {
            controller: name,
            baseline: BASELINE_NAMES[b],
            source,
        })?;
    }
    let mut cfg = default_config(config);
    cfg.pd.enabled = true;
    cfg.pd.ar = Some(v.to_vec());
    cfg.pd.sigma_v2 = std::array::from_fn(|b| sigma_v2[b]);
    cfg.pd.sigma_w2 = *sigma_w2;
    cfg.pd.kalman_gain = None;
    cfg.pd.controller = kind;
    Ok(cfg)
}

/// What is computed once from the input: the values that replace leading NaNs, the counts.
struct Prepared {
    first_pol: [f64; N_BASE],
    first_flux: [f64; N_TEL],
}

impl Prepared {
    fn new(input: &RerunInput) -> Result<Prepared, RerunError> {
        let n = input.pol_um.len();
        if input.flux.len() != n || input.time_s.len() != n {
            return Err(RerunError::Lengths {
                pol: n,
                flux: input.flux.len(),
                time: input.time_s.len(),
            });
        }
        if n == 0 {
            return Err(RerunError::Empty);
        }
        if let Some(k) = input.time_s.iter().position(|t| !t.is_finite()) {
            return Err(RerunError::NoFiniteValue {
                what: format!("time_s (DIT {k} is not finite)"),
            });
        }
        let mut first_pol = [0.0; N_BASE];
        for b in 0..N_BASE {
            first_pol[b] = input
                .pol_um
                .iter()
                .map(|r| r[b])
                .find(|x| x.is_finite())
                .ok_or_else(|| RerunError::NoFiniteValue {
                    what: format!("pol_um[{}]", BASELINE_NAMES[b]),
                })?;
        }
        let mut first_flux = [0.0; N_TEL];
        for t in 0..N_TEL {
            first_flux[t] = input
                .flux
                .iter()
                .map(|r| r[t])
                .find(|x| x.is_finite())
                .ok_or_else(|| RerunError::NoFiniteValue {
                    what: format!("flux[{}]", t + 1),
                })?;
        }
        Ok(Prepared {
            first_pol,
            first_flux,
        })
    }
}

/// One closed loop from the beginning of the input with configuration `cfg`.
fn run_loop(
    input: &RerunInput,
    prepared: &Prepared,
    cfg: &CoreConfig,
    name: &'static str,
) -> Result<RerunResult, RerunError> {
    let core_err = |source| RerunError::Core {
        controller: name,
        source,
    };
    let inst = input.instrument;
    let mut core = Core::new(cfg.clone(), inst).map_err(core_err)?;
    let mut plant = Plant::new(cfg.piezo.taps, cfg.offload.delay_dit, cfg.lambda0_um);
    let mut rng = ChaCha8Rng::seed_from_u64(input.seed);
    let vis = [Complex64::new(1.0, 0.0); N_BASE];
    let mut pixels = vec![0.0f32; inst.npix()];
    let rad_per_um = 2.0 * PI / cfg.lambda0_um;
    let photons_per_adu = 1.0 / inst.gain_adu_per_e;

    let mut pol = prepared.first_pol;
    let mut flux_adu = prepared.first_flux;
    let mut filled_pol = [0usize; N_BASE];
    let mut filled_flux = 0usize;
    let mut closure_sum = [0.0; N_BASE];
    let mut previous_opd: Option<[f64; N_BASE]> = None;

    let mut first_tracking: Option<usize> = None;
    let mut window = 0usize;
    let mut tracked = [0usize; N_BASE];
    let mut sum_true = [0.0; N_BASE];
    let mut sum_meas = [0.0; N_BASE];
    let mut sum_var = [0.0; N_BASE];
    // Phase variances reach far below the S/N histogram's 1e-3: 1e-10..1e4 rad².
    let mut hist: Vec<LogHistogram> = vec![LogHistogram::with_range(1e-10, 14); N_BASE];

    let n = input.pol_um.len();
    for k in 0..n {
        for b in 0..N_BASE {
            let x = input.pol_um[k][b];
            if x.is_finite() {
                pol[b] = x;
            } else {
                filled_pol[b] += 1;
            }
        }
        for t in 0..N_TEL {
            let x = input.flux[k][t];
            if x.is_finite() {
                flux_adu[t] = x;
            } else {
                filled_flux += 1;
            }
        }
        // Least-squares pistons of the POL (µm); what pistons cannot make is reported.
        let pistons_um = opd_to_pistons(&pol);
        let consistent = pistons_to_opd(&pistons_um);
        for b in 0..N_BASE {
            closure_sum[b] += (pol[b] - consistent[b]).powi(2);
        }
        let act = plant.actuator_phase();
        let total: [f64; N_TEL] = std::array::from_fn(|t| pistons_um[t] * rad_per_um + act[t]);
        let opd = pistons_to_opd(&total);
        let photons: [f64; N_TEL] = flux_adu.map(|f| (f * photons_per_adu).max(0.0));
        synthesize_frame(
            inst,
            cfg.lambda0_um,
            &opd,
            Some(previous_opd.as_ref().unwrap_or(&opd)),
            &photons,
            &vis,
            &mut pixels,
        );
        previous_opd = Some(opd);
        add_noise(inst, cfg.pixels.excess_noise_f2, &mut rng, &mut pixels);
        let tm = core
            .step(&Frame {
                time_s: input.time_s[k],
                pixels: &pixels,
            })
            .map_err(core_err)?;
        plant.apply_telemetry(&tm);

        if first_tracking.is_none() && tm.state == TrackState::Tracking {
            first_tracking = Some(k);
        }
        if first_tracking.is_none() {
            continue;
        }
        window += 1;
        if tm.state != TrackState::Tracking {
            continue;
        }
        let offsets: [f64; N_TEL] = std::array::from_fn(|t| tm.u_mod[t] + tm.u_search[t]);
        let set = pistons_to_opd(&offsets);
        for b in 0..N_BASE {
            if !(tm.weights[b] > 0.0 && tm.var_phi[b].is_finite()) {
                continue;
            }
            tracked[b] += 1;
            let r_true = wrap(opd[b] - set[b] - tm.ref_phi[b]);
            let r_meas = wrap(tm.phi[b] - set[b] - tm.ref_phi[b]);
            sum_true[b] += r_true * r_true;
            sum_meas[b] += r_meas * r_meas;
            sum_var[b] += tm.var_phi[b];
            hist[b].push(tm.var_phi[b]);
        }
    }
    let Some(first) = first_tracking else {
        return Err(RerunError::NeverTracked {
            controller: name,
            n_dit: n,
        });
    };
    let nm = |ms_rad2: f64| ms_rad2.max(0.0).sqrt() / rad_per_um * 1e3;
    let mut res = RerunResult {
        controller: name.to_string(),
        rms_nm: [f64::NAN; N_BASE],
        rms_nm_noise_subtracted: [f64::NAN; N_BASE],
        tracking_ratio: [0.0; N_BASE],
        n_dit: n,
        rms_nm_measured: [f64::NAN; N_BASE],
        mean_var_phi: [f64::NAN; N_BASE],
        median_var_phi: [f64::NAN; N_BASE],
        sigma_w2: cfg.pd.sigma_w2,
        acquisition_dits: first,
        closure_rms_nm: closure_sum.map(|s| (s / n as f64).sqrt() * 1e3),
        filled_pol,
        filled_flux,
    };
    for b in 0..N_BASE {
        res.tracking_ratio[b] = tracked[b] as f64 / window as f64;
        if tracked[b] == 0 {
            continue;
        }
        let c = tracked[b] as f64;
        let mean_var = sum_var[b] / c;
        res.rms_nm[b] = nm(sum_true[b] / c);
        res.rms_nm_measured[b] = nm(sum_meas[b] / c);
        res.rms_nm_noise_subtracted[b] = nm(sum_meas[b] / c - mean_var);
        res.mean_var_phi[b] = mean_var;
        res.median_var_phi[b] = hist[b].median();
    }
    Ok(res)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_median_matches_sorted_median() {
        // Log-uniform values: the exact median of the sorted sample against the histogram's.
        let xs: Vec<f64> = (0..10_001)
            .map(|i| 10f64.powf(-3.0 + 2.0 * ((i * 7919) % 10_001) as f64 / 10_000.0))
            .collect();
        let mut h = LogHistogram::with_range(1e-10, 14);
        xs.iter().for_each(|&x| h.push(x));
        let mut s = xs.clone();
        s.sort_by(f64::total_cmp);
        let exact = s[s.len() / 2];
        // The shared histogram on the variance range: within its 0.12 % accuracy, so within 0.7 %.
        assert!(
            (h.median() / exact - 1.0).abs() < 7e-3,
            "{} vs {exact}",
            h.median()
        );
        assert!(LogHistogram::new().median().is_nan());
    }
}
