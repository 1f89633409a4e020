//! The real-time core: `Core::step(&Frame) -> Telemetry`, in the order of the paper.
//!
//! Each DIT (DESIGN.md §4): pixels → P2VM → estimators ([`estimators`], Sect. "sec:estim") →
//! telescope-loss detection and weights ([`weighting`], Sect. "sec:I") → reference vectors
//! ([`mod@reference`], Sect. "sc:reference") → state machine (Sect. "sec:fringeSearch") → group-delay
//! controller, modulation and fringe search ([`gd`], Sect. "sec:control2") → phase-delay
//! controller ([`pd`], Sect. "sec:control3") → command, clip, offload ([`actuators`]).
//!
//! The core is pure and "sans-IO": no I/O, no clock (time comes with the frame), and no heap
//! allocation per frame — every buffer is sized in [`Core::new`]. The same code runs in
//! `simulate` (closed loop) and `replay` (re-run). Every evolving quantity lives in
//! [`CoreState`], which can be snapshotted and restored so that a replay can start from the state
//! a simulation had at its first recorded frame and reproduce its commands exactly.
//!
//! A state machine of three states: IDLE (controllers stopped, commands at rest), SEARCHING and
//! TRACKING (both controllers run in both; the only difference is the fringe search). SEARCHING →
//! TRACKING when the rank reaches the target; TRACKING → SEARCHING when it stays below for the
//! configured delay (1 s). Rank changes never reset `u'_GD`, `x̂` or `x_P`.

pub mod actuators;
pub mod angle;
pub mod estimators;
pub mod gd;
pub mod pd;
pub mod reference;
pub mod running;
pub mod weighting;

use crate::config::{ConfigError, CoreConfig, AR_ORDER};
use crate::geometry::{pistons_to_opd, BASELINES, N_BASE, N_TEL, N_TRI};
use crate::ident::riccati::{kalman_gain_ar, RiccatiError};
use crate::instrument::{Instrument, InstrumentError};
use actuators::{ActuatorModel, ActuatorState};
use estimators::{Estimates, Estimator, EstimatorState};
use gd::{GdState, SearchState};
use pd::{PdModel, PdState};
use reference::ReferenceState;
use running::Ring;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// State of the fringe tracker (OPDC `STATE` codes 0, 1, 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum TrackState {
    /// Stopped by the operator.
    #[default]
    Idle = 0,
    /// Looking for fringes.
    Searching = 1,
    /// Fringes found on enough baselines (rank ≥ target).
    Tracking = 2,
}

/// One DIT of detector data.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// Time since the acquisition start (s).
    pub time_s: f64,
    /// Pixels in ADU, frame layout of [`Instrument::pixel_index`].
    pub pixels: &'a [f32],
}

/// Errors of the core.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CoreError {
    /// Invalid configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Inconsistent instrument.
    #[error(transparent)]
    Instrument(#[from] InstrumentError),
    /// The Riccati equation of a baseline's model could not be solved.
    #[error("Kalman gain of baseline {baseline}: {source}")]
    Riccati {
        /// Baseline name.
        baseline: &'static str,
        /// The solver's error.
        source: RiccatiError,
    },
    /// A frame with the wrong number of pixels.
    #[error("frame has {got} pixels, the instrument has {expected}")]
    FrameSize {
        /// Expected number of pixels.
        expected: usize,
        /// Received.
        got: usize,
    },
    /// A snapshot from a core with another configuration or instrument.
    #[error("snapshot does not fit this core: {0}")]
    Snapshot(String),
}

/// Everything the core computes in one DIT.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Telemetry {
    /// Frame number since the core was created (or restored).
    pub frame: u64,
    /// Time of the frame (s).
    pub time_s: f64,
    /// Science frame index (modulation pattern = index mod 4).
    pub science_frame: u64,
    /// Flux per beam F_i (ADU).
    pub flux: [f64; N_TEL],
    /// Phase delay Φ (rad, wrapped).
    pub phi: [f64; N_BASE],
    /// Phase variance (rad²; +∞ while invalid).
    pub var_phi: [f64; N_BASE],
    /// S/N per baseline `1/√Var Φ` (0 while invalid).
    pub snr: [f64; N_BASE],
    /// Group delay Ψ (rad of Ψ).
    pub psi: [f64; N_BASE],
    /// Ψ is valid.
    pub psi_valid: bool,
    /// Closure phases used, from the phase delay (rad).
    pub theta_pd: [f64; N_TRI],
    /// Closure phases used, from the group delay (rad).
    pub theta_gd: [f64; N_TRI],
    /// Dropped (noisiest) triangle, 0..4.
    pub dropped_triangle: usize,
    /// Reference vector for Φ (rad).
    pub ref_phi: [f64; N_BASE],
    /// Reference vector for Ψ (rad).
    pub ref_psi: [f64; N_BASE],
    /// Baseline weights w (rad⁻²; 0 = not tracked).
    pub weights: [f64; N_BASE],
    /// Rank of `I_GD⁶`.
    pub rank: usize,
    /// Telescopes flagged lost from their flux.
    pub lost: [bool; N_TEL],
    /// State machine.
    pub state: TrackState,
    /// GD error after the first projection (rad of Ψ).
    pub gd_error: [f64; N_BASE],
    /// PD innovation, wrapped (rad).
    pub pd_innovation: [f64; N_BASE],
    /// u_GD (rad per beam).
    pub u_gd: [f64; N_TEL],
    /// u_PD (rad per beam).
    pub u_pd: [f64; N_TEL],
    /// u_search (rad per beam).
    pub u_search: [f64; N_TEL],
    /// u_modulation (rad per beam).
    pub u_mod: [f64; N_TEL],
    /// Total command u (rad per beam).
    pub u: [f64; N_TEL],
    /// Piezo command after offload and clip (rad per beam).
    pub u_piezo: [f64; N_TEL],
    /// Piezo command (V), `PIEZO_DL_OFFSET`.
    pub piezo_volts: [f64; N_TEL],
    /// Piezo command clipped to the range this DIT.
    pub clipped: [bool; N_TEL],
    /// Delay-line offsets (m), `VLTI_DL_OFFSET`.
    pub dl_m: [f64; N_TEL],
    /// Kalman prediction `C_V A_V^{n_DIT} x̂` (rad), `KALMAN_OPD`.
    pub kalman_opd: [f64; N_BASE],
    /// Modelled actuator phase on each baseline `M C_P x_P` (rad) used in the innovation.
    pub actuator_opd: [f64; N_BASE],
    /// Pixels excluded this DIT (NaN, saturated, flagged).
    pub excluded_pixels: u32,
}

impl Telemetry {
    /// The OPDC `BASELINE_STATE` bit field written by `simulate`: bits 0–3 telescope OK (not
    /// lost), bits 4–9 baseline tracked (w > 0) in canonical order, bit 10 Kalman on.
    pub fn baseline_state(&self, kalman_on: bool) -> u32 {
        let mut bits = 0u32;
        for t in 0..N_TEL {
            if !self.lost[t] {
                bits |= 1 << t;
            }
        }
        for b in 0..N_BASE {
            if self.weights[b] > 0.0 {
                bits |= 1 << (4 + b);
            }
        }
        if kalman_on {
            bits |= 1 << 10;
        }
        bits
    }
}

/// Every evolving quantity of the core. `Clone` is the snapshot; serde writes it to truth files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CoreState {
    /// Frames processed.
    pub frame: u64,
    /// Science frame of the previous DIT (`None` before the first).
    pub science_frame: Option<u64>,
    /// State machine.
    pub state: TrackState,
    /// Consecutive DITs with the rank below target while TRACKING.
    pub low_rank_dits: u64,
    /// Estimator windows.
    pub estimators: EstimatorState,
    /// Moving average of the mean flux (telescope loss).
    pub mean_flux: Ring<f64>,
    /// Short average of each beam's flux (the variance window), compared with `mean_flux`.
    pub beam_flux: Ring<f64>,
    /// Reference-vector state.
    pub reference: ReferenceState,
    /// GD integrator.
    pub gd: GdState,
    /// Fringe search.
    pub search: SearchState,
    /// Kalman states.
    pub pd: PdState,
    /// Actuator histories.
    pub actuators: ActuatorState,
}

/// The evolving part of the control half: [`CoreState`] without the estimator windows.
#[derive(Debug, Clone, PartialEq)]
struct ControlState {
    frame: u64,
    science_frame: Option<u64>,
    state: TrackState,
    low_rank_dits: u64,
    mean_flux: Ring<f64>,
    beam_flux: Ring<f64>,
    reference: ReferenceState,
    gd: GdState,
    search: SearchState,
    pd: PdState,
    actuators: ActuatorState,
}

impl CoreState {
    fn from_parts(estimators: &EstimatorState, c: &ControlState) -> CoreState {
        CoreState {
            frame: c.frame,
            science_frame: c.science_frame,
            state: c.state,
            low_rank_dits: c.low_rank_dits,
            estimators: estimators.clone(),
            mean_flux: c.mean_flux.clone(),
            beam_flux: c.beam_flux.clone(),
            reference: c.reference.clone(),
            gd: c.gd.clone(),
            search: c.search.clone(),
            pd: c.pd.clone(),
            actuators: c.actuators.clone(),
        }
    }

    fn into_parts(self) -> (EstimatorState, ControlState) {
        (
            self.estimators,
            ControlState {
                frame: self.frame,
                science_frame: self.science_frame,
                state: self.state,
                low_rank_dits: self.low_rank_dits,
                mean_flux: self.mean_flux,
                beam_flux: self.beam_flux,
                reference: self.reference,
                gd: self.gd,
                search: self.search,
                pd: self.pd,
                actuators: self.actuators,
            },
        )
    }
}

/// The control half of the core: everything [`Core::step`] does after the estimators —
/// telescope loss, weights, references, state machine, group-delay and phase-delay
/// controllers, command and offload — from one DIT's [`Estimates`].
///
/// The estimators depend on the frames only, never on the commands, so the two halves can run
/// as a pipeline ([`Core::split`]): `replay` runs the [`Estimator`] a block of frames ahead, on
/// its reader thread, and this half on its own.
#[derive(Debug, Clone)]
pub struct Controller {
    config: CoreConfig,
    r: f64,
    dead_zone: f64,
    searching_delay: u64,
    search_amplitude_step: f64,
    pd_model: PdModel,
    actuators: ActuatorModel,
    state: ControlState,
}

/// The real-time core: an [`Estimator`] and a [`Controller`], stepped together.
#[derive(Debug, Clone)]
pub struct Core {
    estimator: Estimator,
    controller: Controller,
}

impl Core {
    /// Build a core; validates the configuration and instrument, solves the Riccati equations of
    /// the phase-delay models (unless explicit gains are given).
    pub fn new(config: CoreConfig, instrument: &Instrument) -> Result<Core, CoreError> {
        config.validate()?;
        instrument.validate()?;
        let r = config
            .r_factor
            .unwrap_or_else(|| instrument.r_factor(config.lambda0_um));
        if !(r.is_finite() && r > 1.0) {
            return Err(CoreError::Config(ConfigError {
                field: "r_factor".into(),
                value: r.to_string(),
                reason: "the wavelengths give no usable R; set r_factor".into(),
            }));
        }
        if config.gd.dead_zone >= 0.5 * r {
            return Err(CoreError::Config(ConfigError {
                field: "gd.dead_zone".into(),
                value: config.gd.dead_zone.to_string(),
                reason: format!("covers the whole ±π range of Ψ at R = {r:.1}"),
            }));
        }
        let pd_model = pd_model(&config)?;
        let mut normalised_taps = [[0.0; 5]; N_TEL];
        let mut gain = [0.0; N_TEL];
        for t in 0..N_TEL {
            gain[t] = config.piezo.taps[t].iter().sum();
            normalised_taps[t] = config.piezo.taps[t].map(|a| a / gain[t]);
        }
        let rad_per_um = 2.0 * PI / config.lambda0_um;
        let actuators = ActuatorModel {
            normalised_taps,
            gain,
            half_range: 0.5 * config.piezo.range_um * rad_per_um,
            k_off: if config.offload.enabled {
                1.0 / (config.offload.time_constant_s * config.rate_hz)
            } else {
                0.0
            },
            dl_delay: config.offload.delay_dit,
        };
        let estimator = Estimator::new(instrument, &config);
        let state = ControlState {
            frame: 0,
            science_frame: None,
            state: if config.state_machine.start_searching {
                TrackState::Searching
            } else {
                TrackState::Idle
            },
            low_rank_dits: 0,
            mean_flux: Ring::new(config.dits(config.telescope_loss.window_s), 1),
            beam_flux: Ring::new(config.averaging.variance, N_TEL),
            reference: ReferenceState::default(),
            gd: GdState::default(),
            search: {
                let mut s = SearchState::default();
                s.restart_sawtooth();
                s
            },
            pd: PdState::new(&pd_model),
            actuators: ActuatorState::new(&actuators),
        };
        Ok(Core {
            estimator,
            controller: Controller {
                dead_zone: config.gd.dead_zone * 2.0 * PI / r,
                searching_delay: config.dits(config.state_machine.searching_delay_s) as u64,
                search_amplitude_step: config.search.amplitude_step_um * rad_per_um,
                r,
                pd_model,
                actuators,
                state,
                config,
            },
        })
    }

    /// The configuration in effect.
    pub fn config(&self) -> &CoreConfig {
        &self.controller.config
    }

    /// The ratio R between phase delay and group delay in use.
    pub fn r_factor(&self) -> f64 {
        self.controller.r
    }

    /// The phase-delay model in use (AR rows, Kalman gains, n_DIT).
    pub fn pd_model(&self) -> &PdModel {
        &self.controller.pd_model
    }

    /// Current state machine state.
    pub fn track_state(&self) -> TrackState {
        self.controller.state.state
    }

    /// Operator command: start the fringe tracker (IDLE → SEARCHING).
    pub fn start(&mut self) {
        let st = &mut self.controller.state;
        if st.state == TrackState::Idle {
            st.enter_searching();
        }
    }

    /// Operator command: stop (→ IDLE). The search offsets are reset; the integrators are kept.
    pub fn stop(&mut self) {
        let st = &mut self.controller.state;
        st.state = TrackState::Idle;
        st.search.reset();
    }

    /// A copy of every evolving quantity.
    pub fn snapshot(&self) -> CoreState {
        CoreState::from_parts(&self.estimator.state, &self.controller.state)
    }

    /// Restore a snapshot taken from a core with the same configuration and instrument.
    pub fn restore(&mut self, state: CoreState) -> Result<(), CoreError> {
        // The core's own windows were sized by `Core::new` and never change length, so they are
        // the reference a snapshot must fit.
        let own = &self.controller.state;
        if !state.estimators.fits(&self.estimator.state) {
            return Err(CoreError::Snapshot(
                "estimator windows have other lengths, widths or an inconsistent content".into(),
            ));
        }
        if state.actuators.dl_history.len() != own.actuators.dl_history.len() {
            return Err(CoreError::Snapshot(
                "delay-line history length differs".into(),
            ));
        }
        if !state.mean_flux.same_shape(&own.mean_flux)
            || !state.beam_flux.same_shape(&own.beam_flux)
        {
            return Err(CoreError::Snapshot("flux windows differ".into()));
        }
        state
            .pd
            .fits(&self.controller.pd_model)
            .map_err(CoreError::Snapshot)?;
        let (estimators, control) = state.into_parts();
        self.estimator.state = estimators;
        self.controller.state = control;
        Ok(())
    }

    /// Process one DIT: the estimators, then the control half.
    pub fn step(&mut self, frame: &Frame) -> Result<Telemetry, CoreError> {
        let est = self.estimator.estimate(frame.pixels)?;
        Ok(self.controller.control(frame.time_s, &est))
    }

    /// The two halves, for a pipeline: `e.estimate(pixels)` then `c.control(time_s, &est)` on
    /// each frame in order gives what [`Core::step`] gives, bit for bit.
    pub fn split(self) -> (Estimator, Controller) {
        (self.estimator, self.controller)
    }

    /// The last DIT's coherent fluxes Γ' per baseline and (channel, pol), index `b·nk + k` with
    /// `k = channel + nwave·pol` (Eq. "eq:P2VM" and the dispersion correction): what the
    /// visibilities of `replay` are made of.
    pub fn coherent_flux(&self) -> &[num_complex::Complex64] {
        self.estimator.coherent_flux()
    }

    /// The last DIT's fluxes F_t per (channel, pol), index `t·nk + k`.
    pub fn channel_flux(&self) -> &[f64] {
        self.estimator.channel_flux()
    }
}

impl ControlState {
    fn enter_searching(&mut self) {
        self.state = TrackState::Searching;
        self.low_rank_dits = 0;
        self.search.restart_sawtooth();
    }
}

impl Controller {
    /// The ratio R between phase delay and group delay in use.
    pub fn r_factor(&self) -> f64 {
        self.r
    }

    /// Everything after the estimators, for the DIT at `time_s` (s since the acquisition start)
    /// whose estimates are `est`.
    pub fn control(&mut self, time_s: f64, est: &Estimates) -> Telemetry {
        let cfg = &self.config;
        let st = &mut self.state;
        let mut tm = Telemetry {
            frame: st.frame,
            time_s,
            ..Telemetry::default()
        };
        st.frame += 1;

        // Science frame and detector reset.
        let science_frame = cfg.modulation.frame_at(time_s);
        let science_reset = st.science_frame != Some(science_frame);
        st.science_frame = Some(science_frame);
        tm.science_frame = science_frame;

        tm.flux = est.flux;
        tm.phi = est.phi;
        tm.var_phi = est.var_phi;
        tm.psi = est.psi;
        tm.psi_valid = est.psi_valid;
        tm.excluded_pixels = est.excluded_pixels;
        for b in 0..N_BASE {
            tm.snr[b] = if est.var_phi[b].is_finite() {
                1.0 / est.var_phi[b].sqrt()
            } else {
                0.0
            };
        }

        // Telescope loss: ⟨F_t⟩_5 < k · ⟨mean F⟩_window. The short average keeps single noisy DITs
        // of a faint target from flagging a telescope; k = 0 disables the detector.
        let finite = |x: f64| if x.is_finite() { x } else { 0.0 };
        let mean_now = est.flux.iter().sum::<f64>() / N_TEL as f64;
        st.mean_flux.push(&[finite(mean_now)]);
        st.beam_flux.push(&est.flux.map(finite));
        let mean_avg = st.mean_flux.sum()[0] / st.mean_flux.count() as f64;
        let k = cfg.telescope_loss.fraction;
        for t in 0..N_TEL {
            let beam_avg = st.beam_flux.sum()[t] / st.beam_flux.count() as f64;
            tm.lost[t] = k > 0.0 && !(beam_avg >= k * mean_avg && mean_avg > 0.0);
        }

        // Weights (Sect. "sec:I").
        let snr_gd2 = cfg.snr_gd * cfg.snr_gd;
        let mut tracked = [false; N_BASE];
        for (b, &(i, j)) in BASELINES.iter().enumerate() {
            let ok = est.psi_valid
                && 1.0 / est.var_phi_40[b] >= snr_gd2
                && est.var_phi[b].is_finite()
                && !tm.lost[i]
                && !tm.lost[j];
            tracked[b] = ok;
            tm.weights[b] = if ok { 1.0 / est.var_phi[b] } else { 0.0 };
        }
        let proj = weighting::projections(&tm.weights, cfg.snr_pd);
        tm.rank = proj.rank;

        // Reference vectors (Sect. "sc:reference").
        let refs = st.reference.update(
            cfg.averaging.closure,
            science_reset,
            &est.var_phi_300,
            &tracked,
            &est.theta_pd_raw,
            &est.theta_gd_raw,
        );
        tm.theta_pd = refs.theta_pd;
        tm.theta_gd = refs.theta_gd;
        tm.ref_phi = refs.ref_phi;
        tm.ref_psi = refs.ref_psi;
        tm.dropped_triangle = st.reference.dropped;

        // State machine (Sect. "sec:fringeSearch").
        let target = cfg.state_machine.target_rank;
        match st.state {
            TrackState::Idle => {}
            TrackState::Searching => {
                if proj.rank >= target {
                    st.state = TrackState::Tracking;
                    st.low_rank_dits = 0;
                }
            }
            TrackState::Tracking => {
                if proj.rank < target {
                    st.low_rank_dits += 1;
                    if st.low_rank_dits > self.searching_delay {
                        st.state = TrackState::Searching;
                        st.low_rank_dits = 0;
                        st.search.restart_sawtooth();
                    }
                } else {
                    st.low_rank_dits = 0;
                }
            }
        }
        tm.state = st.state;

        // Delay lines move first: DL_n depends only on the previous piezo command.
        st.actuators.advance_delay_lines(&self.actuators);
        let actuator_phase = st.actuators.actuator_phase(&self.actuators);
        tm.actuator_opd = pistons_to_opd(&actuator_phase);

        if st.state != TrackState::Idle {
            // Group delay (Sect. "sec:control2").
            let gd_out = st.gd.step(
                &refs.ref_psi,
                &est.psi,
                &proj.i_gd6,
                cfg.gd.gain,
                self.r,
                self.dead_zone,
            );
            tm.gd_error = gd_out.error;
            tm.u_gd = gd_out.u_gd;
            if cfg.modulation.enabled {
                tm.u_mod = gd::modulation(science_frame);
            }
            if st.state == TrackState::Searching {
                let before = st.search.u_search;
                st.search.step(
                    &proj.i_gd4,
                    &cfg.search.factors,
                    cfg.search.speed_rad_per_dit,
                    self.search_amplitude_step,
                );
                // The long-range search is the delay lines' job (Fig. "fig:loss"): its increment
                // goes to them directly, so the piezo never carries it towards its range limit.
                let delta: [f64; N_TEL] =
                    std::array::from_fn(|t| st.search.u_search[t] - before[t]);
                st.actuators.add_to_delay_lines(&delta);
            }
            tm.u_search = st.search.u_search;
            // Phase delay (Sect. "sec:control3").
            if cfg.pd.enabled {
                let pd_out = st.pd.step(
                    &self.pd_model,
                    &refs.ref_phi,
                    &est.phi,
                    &tm.actuator_opd,
                    &est.var_phi,
                    &proj,
                );
                tm.pd_innovation = pd_out.innovation;
                tm.kalman_opd = pd_out.kalman_opd;
                tm.u_pd = pd_out.u_pd;
            }
        }
        for t in 0..N_TEL {
            tm.u[t] = tm.u_gd[t] + tm.u_mod[t] + tm.u_search[t] + tm.u_pd[t];
        }
        let dl = st.actuators.delay_lines();
        let (u_piezo, clipped) = st.actuators.command(&self.actuators, &tm.u);
        tm.u_piezo = u_piezo;
        tm.clipped = clipped;
        let m_per_rad = cfg.lambda0_um * 1e-6 / (2.0 * PI);
        for t in 0..N_TEL {
            tm.piezo_volts[t] = u_piezo[t] / self.actuators.gain[t];
            tm.dl_m[t] = dl[t] * m_per_rad;
        }
        tm
    }
}

/// The phase-delay model from the configuration: AR rows (random walk by default) and gains
/// (explicit, or the asymptotic Kalman gain of each baseline's Riccati equation); for the
/// time-varying controller also the initial filtered covariances from the asymptotic solution.
fn pd_model(config: &CoreConfig) -> Result<PdModel, CoreError> {
    let mut v = [[0.0; AR_ORDER]; N_BASE];
    let mut gain = [[0.0; AR_ORDER]; N_BASE];
    let time_varying = config.pd.controller == crate::config::PdController::TimeVarying;
    let mut initial = if time_varying {
        Some(Box::new([[[0.0; AR_ORDER]; AR_ORDER]; N_BASE]))
    } else {
        None
    };
    for b in 0..N_BASE {
        match &config.pd.ar {
            Some(rows) => v[b].copy_from_slice(&rows[b]),
            None => v[b][0] = 1.0,
        }
        match &config.pd.kalman_gain {
            Some(rows) => gain[b].copy_from_slice(&rows[b]),
            None => {
                let sol = kalman_gain_ar(&v[b], config.pd.sigma_v2[b], config.pd.sigma_w2[b])
                    .map_err(|source| CoreError::Riccati {
                        baseline: crate::geometry::BASELINE_NAMES[b],
                        source,
                    })?;
                gain[b].copy_from_slice(&sol.gain);
                if let Some(init) = initial.as_deref_mut() {
                    let sigma_inf: pd::Covariance =
                        std::array::from_fn(|i| std::array::from_fn(|j| sol.sigma[(i, j)]));
                    init[b] = pd::filtered_from_prediction(&sigma_inf, config.pd.sigma_w2[b]);
                }
            }
        }
    }
    let n_dit = config.n_dit();
    let horizon = std::array::from_fn(|b| pd::horizon_row(&v[b], n_dit));
    Ok(PdModel {
        consistent_lags: PdModel::consistent_lags(&v, &gain, &horizon, config.pd.controller),
        read_lags: PdModel::read_lags(&v, &horizon),
        horizon,
        v,
        gain,
        n_dit,
        controller: config.pd.controller,
        sigma_v2: config.pd.sigma_v2,
        initial_covariance: initial,
    })
}
