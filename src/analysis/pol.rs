//! Pseudo-open-loop phase (Eq. "eq:atm", DESIGN.md §5 "POL") and the residual phase.
//!
//! The disturbance a baseline saw is what the detector measured minus what the actuators did:
//!
//! `Φ_ATM = unwrap(wrap(Φ − M·[FIR_piezo(u_piezo) + FIR_DL(DL)] − Ref_Φ))`
//!
//! with `FIR_piezo(u)_t = Σ_{k=1..5} a_{t,k} u_{t,n−k}` (taps in rad/V of Table "tb:gain", the
//! commands in volts from `PIEZO_DL_OFFSET`) and `FIR_DL(DL)_t = (2π/λ0)·DL_{t,n−d}` (metres
//! from `VLTI_DL_OFFSET`, a pure delay of `d` DIT, DESIGN.md §10). The actuators are removed
//! *before* unwrapping: a 2π group-delay jump seen through the piezo taps makes single-DIT phase
//! steps of 2.5–4 rad that no unwrapping of Φ alone can follow.
//!
//! **Continuity.** Unwrapping follows the previous value (steps below π per DIT) through a
//! *stretch* of DITs. A stretch starts at a DIT at or above the S/N threshold (`snr_gd`) and ends
//! at a gap in TIME, a missing or non-finite command row (the piezo history then refills for
//! five DITs), a beam whose flux falls below [`FLUX_DROP_FRACTION`] of its recent mean (the S/N,
//! a 5-DIT average, sees a sudden drop-out only DITs later), a non-finite phase — or a DIT below
//! the threshold whose step is not safe to unwrap. DITs below the threshold are *bridged*: they
//! stay in the stretch (and have a POL) while `3·√(VarΦ_n + VarΦ_{n−1} + q) ≤ π`, with `VarΦ`
//! the core's phase variance of the two DITs (Eq. "eq:varPhi") and `q` the variance per DIT of
//! the disturbance's own motion, estimated over the stretch's good DITs (an exponential mean of
//! the squared steps minus their measurement noise). A slip the noise still causes is what the
//! order check below finds.
//!
//! **Fringe order, checked at every DIT.** `R·Ψ` is the total phase of the baseline without 2π
//! ambiguity (within the coherence length), averaged over the last `gd_window` DITs, so each DIT
//! whose window lies in the stretch gives an estimate of the order in fringes,
//! `a_n = (R·Ψ_n − ⟨u + M·act + Ref_Φ⟩_window) / 2π` (comparing with the instantaneous phase
//! instead is a fringe off after every modulation step: Ψ lags it by half its window). One
//! window's `a_n` is too noisy to decide a fringe at low S/N (1.8 rad of `R·Ψ` noise at S/N ≈ 3),
//! so the POL is an offline product decided with later DITs: the output of DIT `m` comes
//! [`POL_LOOKAHEAD`] DITs after its input, and
//! - a stretch's order is first anchored on the mean of `a` over its DITs from `m` to
//!   `m + POL_LOOKAHEAD` (so the POL starts with the stretch, not a window later);
//! - then, at every DIT, the mean of `a` over `m ± ORDER_HALF_WINDOW` (within the stretch) is
//!   compared with the order in use; beyond half a fringe plus [`ORDER_HYSTERESIS`] the order is
//!   corrected to the nearest integer and the correction counted
//!   ([`PolReconstructor::order_changes`]). A slip at DIT `s` is corrected about
//!   `gd_window/2 + (0.5 + hysteresis)·(2·128 + 1) − 128` ≈ 72 DITs after it (≈ 80 ms at 909 Hz);
//!   with the correct order the mean of 257 estimates has 6 independent windows, so a false
//!   correction needs a 5σ excursion at S/N 3.
//! A mean is only trusted over at least `gd_window` estimates; a stretch too short for that
//! has no POL. Memory: rings of [`ORDER_RING`] DITs per baseline, nothing that grows.
//!
//! The residual of a DIT against the set point is [`residual_phase`] here (the re-run core's
//! set point) and [`crate::analysis::set_point`] for the recorded loop's.

use crate::config::PIEZO_TAPS;
use crate::geometry::{pistons_to_opd, wrap, N_BASE, N_TEL};
use std::collections::VecDeque;
use std::f64::consts::PI;

/// DITs between a DIT's input and its POL ([`PolReconstructor::push`] returns the POL of the
/// DIT pushed this many DITs earlier): the lookahead of the order decision.
pub const POL_LOOKAHEAD: usize = 256;
/// Half-width (DITs) of the window of order estimates that can correct the order in a stretch.
pub const ORDER_HALF_WINDOW: usize = 128;
/// Margin beyond half a fringe (in fringes) before the order in use is corrected: the mean of
/// the estimates hovers near 0.5 for a few DITs after a slip, and one correction is made, not a
/// flicker of them.
pub const ORDER_HYSTERESIS: f64 = 0.1;
/// Entries of the per-baseline rings: the window `m − ORDER_HALF_WINDOW − 1 ..= m +
/// POL_LOOKAHEAD` must fit.
pub const ORDER_RING: usize = 512;
const _: () = assert!(ORDER_HALF_WINDOW + POL_LOOKAHEAD + 2 <= ORDER_RING);
/// A bridged DIT's step may have at most this standard deviation: `π / 3` (3σ = π).
const BRIDGE_SIGMAS: f64 = 3.0;
/// Weight of a step in the disturbance's motion variance `q` (≈ 100-DIT memory).
const STEP_EMA_WEIGHT: f64 = 0.01;

/// The actuator models POL needs.
#[derive(Debug, Clone, PartialEq)]
pub struct ActuatorPhaseModel {
    /// Piezo taps a_1..a_5 per beam (rad/V).
    pub piezo_taps: [[f64; PIEZO_TAPS]; N_TEL],
    /// Pure delay of the delay lines (DIT).
    pub dl_delay: usize,
    /// λ0 (µm).
    pub lambda0_um: f64,
}

/// One DIT of input to the POL reconstruction.
#[derive(Debug, Clone, Copy)]
pub struct PolInput {
    /// Measured phase delay Φ (rad, wrapped).
    pub phi: [f64; N_BASE],
    /// Phase variance Var Φ of this DIT (rad², Eq. "eq:varPhi"; +∞ while invalid).
    pub var_phi: [f64; N_BASE],
    /// Reference vector Ref_Φ (rad).
    pub ref_phi: [f64; N_BASE],
    /// Group delay Ψ (rad of Ψ) and whether it is valid.
    pub psi: [f64; N_BASE],
    /// Ψ valid this DIT.
    pub psi_valid: bool,
    /// S/N per baseline.
    pub snr: [f64; N_BASE],
    /// Recorded piezo command of this DIT (V), `PIEZO_DL_OFFSET`; `None` when the row is
    /// missing.
    pub piezo_volts: Option<[f64; N_TEL]>,
    /// Recorded delay-line offsets of this DIT (m), `VLTI_DL_OFFSET` (0 when absent).
    pub dl_m: [f64; N_TEL],
    /// A gap in TIME precedes this DIT.
    pub after_gap: bool,
    /// Flux per beam this DIT (any unit).
    pub flux: [f64; N_TEL],
}

/// A beam whose flux falls below this fraction of its recent mean has no fringes this DIT: the
/// S/N estimate (a 5-DIT average) sees a sudden drop-out only some DITs later.
pub const FLUX_DROP_FRACTION: f64 = 0.25;
/// Weight of a DIT in the recent mean flux (≈ 100-DIT memory).
const FLUX_EMA_WEIGHT: f64 = 0.01;

/// One DIT of one baseline in the order ring.
#[derive(Debug, Clone, Copy)]
struct Entry {
    /// Continuous value `u` in its stretch (rad, arbitrary multiple of 2π); NaN outside one.
    u: f64,
    /// The stretch's number.
    stretch: u64,
    /// Sum and count of the order estimates `a` of the stretch up to this DIT.
    cum_a: f64,
    cum_n: u32,
}

/// A stretch whose DITs are still in the ring.
#[derive(Debug, Clone, Copy)]
struct Stretch {
    id: u64,
    start: usize,
    last: usize,
}

/// Per-baseline state of the reconstruction.
#[derive(Debug, Clone)]
struct BaselineOrder {
    /// The last `u` of the open stretch and that DIT's Var Φ.
    cont: Option<(f64, f64)>,
    /// The open stretch's running order sums.
    cum_a: f64,
    cum_n: u32,
    /// Stretches numbered from 1 (0: none yet).
    next_id: u64,
    /// The last `gd_window` total phases `u + M·act + Ref_Φ` of the open stretch, their sum and
    /// count.
    window: Vec<f64>,
    window_sum: f64,
    window_count: usize,
    /// Variance per DIT of the disturbance's motion (rad²), once estimated.
    motion_var: Option<f64>,
    ring: Vec<Entry>,
    stretches: VecDeque<Stretch>,
    /// The output side: the stretch of the last output DIT and the order in use there (fringes).
    out_stretch: u64,
    out_order: Option<f64>,
    anchored_once: bool,
    reanchors: u32,
    order_changes: u32,
}

impl BaselineOrder {
    fn new(gd_window: usize) -> Self {
        BaselineOrder {
            cont: None,
            cum_a: 0.0,
            cum_n: 0,
            next_id: 1,
            window: vec![0.0; gd_window],
            window_sum: 0.0,
            window_count: 0,
            motion_var: None,
            ring: vec![
                Entry {
                    u: f64::NAN,
                    stretch: 0,
                    cum_a: 0.0,
                    cum_n: 0,
                };
                ORDER_RING
            ],
            stretches: VecDeque::with_capacity(16),
            out_stretch: 0,
            out_order: None,
            anchored_once: false,
            reanchors: 0,
            order_changes: 0,
        }
    }
}

/// Streaming POL reconstruction (one instance per exposure); module documentation for the
/// algorithm.
#[derive(Debug, Clone)]
pub struct PolReconstructor {
    model: ActuatorPhaseModel,
    r_factor: f64,
    snr_threshold: f64,
    gd_window: usize,
    /// Last five piezo commands per beam (V), newest first.
    piezo_history: [[f64; PIEZO_TAPS]; N_TEL],
    /// Delay-line offsets (rad), newest first, `dl_delay + 1` entries.
    dl_history: Vec<[f64; N_TEL]>,
    /// DITs since the command history was (re)filled.
    filled: usize,
    /// Recent mean flux per beam (exponential average over DITs not dropped).
    mean_flux: [Option<f64>; N_TEL],
    baselines: Vec<BaselineOrder>,
    /// Actuator phase of the DITs not yet output, by DIT index modulo [`ORDER_RING`].
    actuator_ring: Vec<[f64; N_BASE]>,
    /// DITs pushed, and output.
    pushed: usize,
    output: usize,
}

/// POL and residual of one DIT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolOutput {
    /// Pseudo-open-loop phase (rad, unwrapped); NaN where the DIT is in no stretch (module
    /// documentation) or its stretch has too few order estimates to anchor it.
    pub pol: [f64; N_BASE],
    /// The modelled actuator phase `M·[FIR_piezo + FIR_DL]` subtracted (rad).
    pub actuator_phase: [f64; N_BASE],
    /// The fringe order was corrected at this DIT (within a stretch; not a first anchoring).
    pub order_changed: [bool; N_BASE],
}

impl PolReconstructor {
    /// A reconstruction with the actuator model, `R`, the S/N below which a DIT is bridged
    /// rather than trusted (`snr_gd` of the core) and the length of the group-delay average
    /// (`averaging.group_delay`, 40 DIT).
    pub fn new(
        model: ActuatorPhaseModel,
        r_factor: f64,
        snr_threshold: f64,
        gd_window: usize,
    ) -> Self {
        let n = model.dl_delay + 1;
        let gd_window = gd_window.max(1);
        PolReconstructor {
            model,
            r_factor,
            snr_threshold,
            gd_window,
            piezo_history: [[0.0; PIEZO_TAPS]; N_TEL],
            dl_history: vec![[0.0; N_TEL]; n],
            filled: 0,
            mean_flux: [None; N_TEL],
            baselines: (0..N_BASE).map(|_| BaselineOrder::new(gd_window)).collect(),
            actuator_ring: vec![[0.0; N_BASE]; ORDER_RING],
            pushed: 0,
            output: 0,
        }
    }

    /// Anchorings of a stretch's fringe order after the first one, per baseline.
    pub fn reanchors(&self) -> [u32; N_BASE] {
        std::array::from_fn(|b| self.baselines[b].reanchors)
    }

    /// Corrections of the fringe order within a stretch, per baseline.
    pub fn order_changes(&self) -> [u32; N_BASE] {
        std::array::from_fn(|b| self.baselines[b].order_changes)
    }

    /// The next DIT; returns the POL of the DIT pushed [`POL_LOOKAHEAD`] DITs before it, once
    /// there is one ([`PolReconstructor::flush`] gives the last ones).
    pub fn push(&mut self, x: &PolInput) -> Option<PolOutput> {
        self.input(x);
        if self.pushed > POL_LOOKAHEAD {
            Some(self.output_next())
        } else {
            None
        }
    }

    /// After the last DIT: the POL of the next DIT not yet output, in order, until none is left.
    pub fn flush(&mut self) -> Option<PolOutput> {
        (self.output < self.pushed).then(|| self.output_next())
    }

    fn input(&mut self, x: &PolInput) {
        let n = self.pushed;
        self.pushed += 1;
        let rad_per_m = 2.0 * PI / (self.model.lambda0_um * 1e-6);
        // The delay lines of this DIT enter the history first: the phase sees DL_{n−d}.
        let nd = self.dl_history.len();
        self.dl_history.copy_within(0..nd - 1, 1);
        self.dl_history[0] = x.dl_m.map(|d| d * rad_per_m);
        let dl = self.dl_history[self.model.dl_delay];
        // The piezo FIR sees the commands of the previous DITs.
        let mut beam = [0.0; N_TEL];
        for t in 0..N_TEL {
            let fir: f64 = self.model.piezo_taps[t]
                .iter()
                .zip(self.piezo_history[t].iter())
                .map(|(a, u)| a * u)
                .sum();
            beam[t] = fir + dl[t];
        }
        let actuator_phase = pistons_to_opd(&beam);
        self.actuator_ring[n % ORDER_RING] = actuator_phase;
        let history_ok = self.filled >= PIEZO_TAPS;
        let mut beam_ok = [true; N_TEL];
        for t in 0..N_TEL {
            let f = x.flux[t];
            match self.mean_flux[t] {
                // A NaN flux counts as a drop.
                Some(m) if f.is_nan() || f < FLUX_DROP_FRACTION * m => beam_ok[t] = false,
                Some(m) => self.mean_flux[t] = Some(m + FLUX_EMA_WEIGHT * (f - m)),
                None if f.is_finite() && f > 0.0 => self.mean_flux[t] = Some(f),
                None => beam_ok[t] = false,
            }
        }
        let w_len = self.gd_window;
        for (b, &(i, j)) in crate::geometry::BASELINES.iter().enumerate() {
            let st = &mut self.baselines[b];
            let w = wrap(x.phi[b] - actuator_phase[b] - x.ref_phi[b]);
            // A NaN delay-line position in the history makes `w` NaN: the stretch ends, and the
            // NaN stays out of the continuity.
            let usable =
                history_ok && beam_ok[i] && beam_ok[j] && !x.after_gap && w.is_finite();
            let good = usable && x.snr[b] >= self.snr_threshold;
            let var = x.var_phi[b];
            let continued = match st.cont {
                Some((_, prev_var)) if usable && !good => st.motion_var.is_some_and(|q| {
                    let s2 = var + prev_var + q.max(0.0);
                    s2.is_finite() && BRIDGE_SIGMAS * s2.sqrt() <= PI
                }),
                Some(_) => usable,
                None => false,
            };
            let u = if continued {
                let (prev, prev_var) = st.cont.expect("continued");
                let u = w + 2.0 * PI * ((prev - w) / (2.0 * PI)).round();
                if good && prev_var.is_finite() {
                    // The squared step less its measurement noise: the disturbance's own motion.
                    let sample = (u - prev) * (u - prev) - var - prev_var;
                    st.motion_var = Some(match st.motion_var {
                        Some(q) => q + STEP_EMA_WEIGHT * (sample - q),
                        None => sample,
                    });
                }
                u
            } else if good {
                // A new stretch.
                st.cum_a = 0.0;
                st.cum_n = 0;
                st.window_sum = 0.0;
                st.window_count = 0;
                st.stretches.push_back(Stretch {
                    id: st.next_id,
                    start: n,
                    last: n,
                });
                st.next_id += 1;
                w
            } else {
                st.cont = None;
                st.ring[n % ORDER_RING].u = f64::NAN;
                continue;
            };
            st.cont = Some((u, var));
            let slot = n % w_len;
            if st.window_count == w_len {
                st.window_sum -= st.window[slot];
            }
            let total = u + actuator_phase[b] + x.ref_phi[b];
            st.window[slot] = total;
            st.window_sum += total;
            st.window_count = (st.window_count + 1).min(w_len);
            if st.window_count == w_len && x.psi_valid && x.psi[b].is_finite() {
                // Ψ averages the last `gd_window` DITs: compared with the mean total phase of
                // the same DITs (a modulation step inside the window moves both alike).
                let a = (self.r_factor * x.psi[b] - st.window_sum / w_len as f64) / (2.0 * PI);
                st.cum_a += a;
                st.cum_n += 1;
            }
            let stretch = st.stretches.back_mut().expect("a stretch is open");
            stretch.last = n;
            st.ring[n % ORDER_RING] = Entry {
                u,
                stretch: stretch.id,
                cum_a: st.cum_a,
                cum_n: st.cum_n,
            };
        }
        match x.piezo_volts {
            // A row whose commands are not all finite is no command: as a missing row.
            Some(v) if v.iter().all(|u| u.is_finite()) => {
                for t in 0..N_TEL {
                    let h = &mut self.piezo_history[t];
                    h.copy_within(0..PIEZO_TAPS - 1, 1);
                    h[0] = v[t];
                }
                self.filled += 1;
            }
            _ => {
                self.filled = 0;
                self.piezo_history = [[0.0; PIEZO_TAPS]; N_TEL];
            }
        }
    }

    /// The POL of DIT `self.output`, decided with the DITs pushed after it.
    fn output_next(&mut self) -> PolOutput {
        let m = self.output;
        self.output += 1;
        let mut pol = [f64::NAN; N_BASE];
        let mut order_changed = [false; N_BASE];
        let min_estimates = self.gd_window as u32;
        for (b, st) in self.baselines.iter_mut().enumerate() {
            let e = st.ring[m % ORDER_RING];
            while st.stretches.front().is_some_and(|s| s.last < m) {
                st.stretches.pop_front();
            }
            if e.u.is_nan() {
                continue;
            }
            let Some(stretch) = st.stretches.front().copied().filter(|s| s.id == e.stretch) else {
                continue;
            };
            if st.out_stretch != stretch.id {
                st.out_stretch = stretch.id;
                st.out_order = None;
            }
            let ahead = if st.out_order.is_some() {
                ORDER_HALF_WINDOW
            } else {
                POL_LOOKAHEAD
            };
            let lo = m.saturating_sub(ORDER_HALF_WINDOW).max(stretch.start);
            let hi = (m + ahead).min(stretch.last);
            let end = st.ring[hi % ORDER_RING];
            let (sum, count) = if lo > stretch.start {
                let before = st.ring[(lo - 1) % ORDER_RING];
                (end.cum_a - before.cum_a, end.cum_n - before.cum_n)
            } else {
                (end.cum_a, end.cum_n)
            };
            if count >= min_estimates {
                let mean = sum / f64::from(count);
                match st.out_order {
                    None => {
                        st.out_order = Some(mean.round());
                        if st.anchored_once {
                            st.reanchors += 1;
                        }
                        st.anchored_once = true;
                    }
                    Some(k) if (mean - k).abs() > 0.5 + ORDER_HYSTERESIS => {
                        st.out_order = Some(mean.round());
                        st.order_changes += 1;
                        order_changed[b] = true;
                    }
                    Some(_) => {}
                }
            }
            if let Some(k) = st.out_order {
                pol[b] = e.u + 2.0 * PI * k;
            }
        }
        PolOutput {
            pol,
            actuator_phase: self.actuator_ring[m % ORDER_RING],
            order_changed,
        }
    }
}

/// The residual phase against the re-run core's set point, `wrap(Φ − Ref_Φ − M(u_mod +
/// u_search))` (rad), per baseline.
pub fn residual_phase(
    phi: &[f64; N_BASE],
    ref_phi: &[f64; N_BASE],
    u_mod: &[f64; N_TEL],
    u_search: &[f64; N_TEL],
) -> [f64; N_BASE] {
    let mut offsets = [0.0; N_TEL];
    for t in 0..N_TEL {
        offsets[t] = u_mod[t] + u_search[t];
    }
    let m = pistons_to_opd(&offsets);
    let mut r = [0.0; N_BASE];
    for b in 0..N_BASE {
        r[b] = wrap(phi[b] - ref_phi[b] - m[b]);
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    fn model() -> ActuatorPhaseModel {
        ActuatorPhaseModel {
            piezo_taps: [[0.5, 4.0, 8.0, 4.0, 1.0]; N_TEL],
            dl_delay: 2,
            lambda0_um: 2.2,
        }
    }

    /// Every output of `inputs`, in DIT order (the delayed ones and the flushed ones).
    fn outputs(rec: &mut PolReconstructor, inputs: &[PolInput]) -> Vec<PolOutput> {
        let mut out: Vec<PolOutput> = inputs.iter().filter_map(|x| rec.push(x)).collect();
        while let Some(o) = rec.flush() {
            out.push(o);
        }
        assert_eq!(out.len(), inputs.len());
        out
    }

    /// A closed loop in the phase domain: the atmosphere drifts by many fringes, the
    /// "controller" is a crude proportional command with 2π jumps; Φ = atm + actuators wrapped.
    /// `change` alters what the reconstruction is given at a DIT (the loop itself runs on).
    /// Returns the POL per DIT and the true atmospheric OPD (rad).
    fn closed_loop(
        rec: &mut PolReconstructor,
        n_dits: usize,
        change: impl Fn(usize, &mut PolInput),
    ) -> Vec<([f64; N_BASE], [f64; N_BASE])> {
        let m = model();
        let g = 17.5;
        let mut volts = [0.0; N_TEL];
        let mut hist = [[0.0; PIEZO_TAPS]; N_TEL];
        let mut dl_hist = [[0.0; N_TEL]; 3];
        let mut dl = [0.0; N_TEL];
        let rad_per_m = 2.0 * PI / 2.2e-6;
        let mut inputs = Vec::with_capacity(n_dits);
        let mut truth = Vec::with_capacity(n_dits);
        for n in 0..n_dits {
            let t = n as f64 / 909.0;
            let atm_p = [
                0.0,
                8.0 * (0.7 * t).sin() + 3.0 * t,
                -5.0 * (1.3 * t).cos(),
                2.0 * t * t,
            ];
            // The delay lines move first (offload of the previous command); the phase sees them
            // `dl_delay` DITs later, the piezo through its taps.
            for b in 0..N_TEL {
                dl[b] += 1e-3 * volts[b] * g / rad_per_m;
            }
            dl_hist.copy_within(0..2, 1);
            dl_hist[0] = dl.map(|d| d * rad_per_m);
            let mut act = [0.0; N_TEL];
            for b in 0..N_TEL {
                act[b] = m.piezo_taps[b]
                    .iter()
                    .zip(hist[b].iter())
                    .map(|(a, u)| a * u)
                    .sum::<f64>()
                    + dl_hist[2][b];
            }
            let total: [f64; N_TEL] = std::array::from_fn(|b| atm_p[b] + act[b]);
            let opd = pistons_to_opd(&total);
            let phi = opd.map(wrap);
            // Commands: cancel the atmosphere roughly, with 2π jumps every 500 DITs.
            for b in 0..N_TEL {
                let jump = if n % 500 == 250 { 2.0 * PI } else { 0.0 };
                volts[b] = (-atm_p[b] + jump - dl_hist[0][b]) / g;
            }
            let mut x = PolInput {
                phi,
                var_phi: [1e-3; N_BASE],
                ref_phi: [0.0; N_BASE],
                psi: opd.map(|o| o / 23.5),
                psi_valid: true,
                snr: [30.0; N_BASE],
                piezo_volts: Some(volts),
                dl_m: dl,
                after_gap: false,
                flux: [1000.0; N_TEL],
            };
            change(n, &mut x);
            inputs.push(x);
            truth.push(pistons_to_opd(&atm_p));
            for b in 0..N_TEL {
                hist[b].copy_within(0..PIEZO_TAPS - 1, 1);
                hist[b][0] = volts[b];
            }
        }
        outputs(rec, &inputs)
            .into_iter()
            .map(|o| o.pol)
            .zip(truth)
            .collect()
    }

    /// The whole-fringe offset of the POL from the truth at DIT n (NaN where there is no POL),
    /// asserting that it is a whole number of fringes.
    fn fringes_off(pol: f64, truth: f64, what: &str) -> f64 {
        let k = (pol - truth) / (2.0 * PI);
        assert!(
            pol.is_nan() || (k - k.round()).abs() < 1e-6,
            "{what}: off by {k} fringes"
        );
        k.round()
    }

    /// POL must give back the atmosphere exactly (the truth's R·Ψ has no noise), from the first
    /// DIT with five commands in the piezo history: the order is anchored with later DITs.
    #[test]
    fn pol_recovers_a_drifting_atmosphere_through_jumps() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        for (n, (pol, truth)) in closed_loop(&mut rec, 3000, |_, _| {}).iter().enumerate() {
            if n < PIEZO_TAPS {
                assert!(pol.iter().all(|p| p.is_nan()), "DIT {n}");
                continue;
            }
            for b in 0..N_BASE {
                assert!(
                    (pol[b] - truth[b]).abs() < 1e-9,
                    "DIT {n} baseline {b}: {} vs {}",
                    pol[b],
                    truth[b]
                );
            }
        }
        assert_eq!(rec.reanchors(), [0; N_BASE]);
        assert_eq!(rec.order_changes(), [0; N_BASE]);
    }

    /// NaN recorded commands (10 rows of `PIEZO_DL_OFFSET`) and NaN delay-line positions (3
    /// rows of `VLTI_DL_OFFSET`) end the stretch as a missing row does — and only for as long
    /// as the piezo history needs to refill: the POL is back, re-anchored, 5 DITs (+ the DL
    /// delay) after them and equals the atmosphere again.
    #[test]
    fn nan_commands_lose_the_order_for_a_while_only() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let out = closed_loop(&mut rec, 3000, |n, x| {
            if (1000..1010).contains(&n) {
                x.piezo_volts = Some([f64::NAN, 0.0, 0.0, 0.0]);
            }
            if (2000..2003).contains(&n) {
                x.dl_m[2] = f64::NAN;
            }
        });
        let back = |from: usize| {
            (from..out.len())
                .find(|&n| out[n].0.iter().all(|p| p.is_finite()))
                .unwrap_or_else(|| panic!("the POL never came back after DIT {from}"))
        };
        assert!(out[1005].0.iter().any(|p| p.is_nan()));
        assert!(back(1010) <= 1010 + PIEZO_TAPS, "back at {}", back(1010));
        assert!(out[2004].0.iter().any(|p| p.is_nan()));
        assert!(back(2003) <= 2003 + 3, "back at {}", back(2003));
        for (n, (pol, truth)) in out.iter().enumerate() {
            for b in 0..N_BASE {
                let k = fringes_off(pol[b], truth[b], &format!("DIT {n} baseline {b}"));
                assert!(k.is_nan() || k == 0.0, "DIT {n} baseline {b}: {k} fringes off");
            }
        }
        assert!(rec.reanchors().iter().all(|&r| r >= 1));
    }

    /// Two outliers of the measured phase on baseline 13 (a phase spike of 2.5 rad, then 5 rad)
    /// make the continuity slip by a fringe; the order check corrects it within 91 DITs (0.1 s
    /// at 909 Hz), counts one change, and the other baselines are untouched.
    #[test]
    fn a_slip_of_the_continuity_is_corrected_and_counted() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let s = 1500;
        let out = closed_loop(&mut rec, 3000, |n, x| {
            if n == s {
                x.phi[1] = wrap(x.phi[1] + 2.5);
            }
            if n == s + 1 {
                x.phi[1] = wrap(x.phi[1] + 5.0);
            }
        });
        // The two spiked DITs themselves are off by a fraction of a fringe.
        let off: Vec<f64> = out
            .iter()
            .enumerate()
            .filter(|(n, _)| *n != s && *n != s + 1)
            .map(|(n, (p, t))| fringes_off(p[1], t[1], &format!("DIT {n}")))
            .filter(|k| !k.is_nan())
            .collect();
        let wrong = off.iter().filter(|&&k| k != 0.0).count();
        assert!(wrong > 0, "the spike made no slip: the test tests nothing");
        assert!(wrong <= 91, "{wrong} DITs a fringe off");
        assert!(off[off.len() - 1000..].iter().all(|&k| k == 0.0));
        assert_eq!(rec.order_changes(), [0, 1, 0, 0, 0, 0]);
    }

    /// R·Ψ with the noise of S/N ≈ 3 (1.8 rad RMS per 40-DIT window, correlated over the
    /// window as a running mean is): over 30 s at 909 Hz no order change and no fringe error.
    #[test]
    fn a_noisy_group_delay_does_not_move_the_order() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // A 40-DIT running mean of white noise of σ√40 has σ per window.
        let sigma_psi = 1.8 / 23.5;
        let n = 27_270;
        let white: Vec<[f64; N_BASE]> = (0..n + 40)
            .map(|_| {
                std::array::from_fn(|_| {
                    sigma_psi * 40f64.sqrt() * rng.sample::<f64, _>(StandardNormal)
                })
            })
            .collect();
        let noise: Vec<[f64; N_BASE]> = (0..n)
            .map(|k| {
                std::array::from_fn(|b| white[k..k + 40].iter().map(|w| w[b]).sum::<f64>() / 40.0)
            })
            .collect();
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let out = closed_loop(&mut rec, n, |k, x| {
            for b in 0..N_BASE {
                x.psi[b] += noise[k][b];
            }
        });
        for (k, (pol, truth)) in out.iter().enumerate().skip(PIEZO_TAPS) {
            for b in 0..N_BASE {
                let f = fringes_off(pol[b], truth[b], &format!("DIT {k} baseline {b}"));
                assert_eq!(f, 0.0, "DIT {k} baseline {b}");
            }
        }
        assert_eq!(rec.order_changes(), [0; N_BASE]);
    }

    /// DITs below the S/N threshold with a small phase variance are bridged (the POL goes on
    /// through them, no re-anchoring); with a variance that makes their step unsafe, the
    /// stretch ends and the POL comes back re-anchored.
    #[test]
    fn low_snr_dits_are_bridged_while_the_step_is_safe() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let out = closed_loop(&mut rec, 3000, |n, x| {
            if n % 50 == 7 && n > 100 {
                // S/N 1.8, Var Φ = 0.3 rad²: 3·√(0.3 + 0.001 + q) < π.
                x.snr = [1.8; N_BASE];
                x.var_phi = [0.3; N_BASE];
            }
        });
        for (n, (pol, truth)) in out.iter().enumerate().skip(PIEZO_TAPS) {
            for b in 0..N_BASE {
                assert!((pol[b] - truth[b]).abs() < 1e-9, "DIT {n} baseline {b}");
            }
        }
        assert_eq!(rec.reanchors(), [0; N_BASE]);

        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let out = closed_loop(&mut rec, 3000, |n, x| {
            if n == 1000 {
                // Var Φ = 1.5 rad²: 3σ > π, not safe.
                x.snr = [0.8; N_BASE];
                x.var_phi = [1.5; N_BASE];
            }
        });
        assert!(out[1000].0.iter().all(|p| p.is_nan()));
        assert!(out[1001].0.iter().all(|p| p.is_finite()));
        assert_eq!(rec.reanchors(), [1; N_BASE]);
    }

    #[test]
    fn residual_removes_the_set_point() {
        let u_mod = [0.0, PI, 0.0, PI];
        let u_search = [0.0, 0.3, -0.2, 0.1];
        let m = pistons_to_opd(&std::array::from_fn(|t| u_mod[t] + u_search[t]));
        let phi = std::array::from_fn(|b| wrap(m[b] + 0.1 + 0.2));
        let r = residual_phase(&phi, &[0.2; N_BASE], &u_mod, &u_search);
        for b in 0..N_BASE {
            assert!((r[b] - 0.1).abs() < 1e-12);
        }
    }

    /// After a gap the order is anchored again with the group delay of the DITs after it.
    #[test]
    fn reanchors_with_the_group_delay_after_a_gap() {
        let m = ActuatorPhaseModel {
            piezo_taps: [[0.0; PIEZO_TAPS]; N_TEL],
            dl_delay: 0,
            lambda0_um: 2.2,
        };
        let mut rec = PolReconstructor::new(m, 23.5, 2.0, 40);
        let x = PolInput {
            phi: [0.0; N_BASE],
            var_phi: [1e-3; N_BASE],
            ref_phi: [0.0; N_BASE],
            psi: [0.0; N_BASE],
            psi_valid: true,
            snr: [30.0; N_BASE],
            piezo_volts: Some([0.0; N_TEL]),
            dl_m: [0.0; N_TEL],
            after_gap: false,
            flux: [1000.0; N_TEL],
        };
        // During the gap the phase moved by 3 fringes + 0.4 rad; Ψ says so once its window
        // holds only DITs after the gap.
        let true_phase = 3.0 * 2.0 * PI + 0.4;
        let mut after = x;
        after.phi = [wrap(true_phase); N_BASE];
        after.psi = [true_phase / 23.5 + 0.02; N_BASE];
        let mut inputs = vec![x; 300];
        inputs.push(PolInput {
            after_gap: true,
            ..after
        });
        inputs.extend(std::iter::repeat_n(after, 300));
        let out = outputs(&mut rec, &inputs);
        assert!(out[299].pol.iter().all(|p| p.abs() < 1e-12));
        assert!(out[300].pol.iter().all(|p| p.is_nan()), "the DIT after the gap");
        for b in 0..N_BASE {
            assert!((out[301].pol[b] - true_phase).abs() < 1e-12, "{}", out[301].pol[b]);
        }
        assert_eq!(rec.reanchors(), [1; N_BASE]);
    }
}
