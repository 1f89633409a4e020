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
//! Unwrapping follows the previous value (steps below π per DIT). The fringe order — which 2π
//! multiple — comes from the group delay: `R·Ψ` is the total phase of the baseline without 2π
//! ambiguity (within the coherence length), averaged over the last `gd_window` DITs, so the
//! multiple is the one that brings the mean of `u + M·act + Ref_Φ` over the same DITs closest to
//! `R·Ψ` (comparing with the instantaneous phase instead fails by a fringe after every
//! modulation step: Ψ lags it by half its window). After a gap in TIME, a DIT below the S/N
//! threshold, a beam whose flux falls below [`FLUX_DROP_FRACTION`] of its recent mean (the S/N,
//! a 5-DIT average, sees a sudden drop-out only DITs later) or a missing command row the order
//! is lost, the POL is NaN, and it is re-anchored once the window holds good DITs only.
//!
//! The residual of a DIT is the measured phase against the set point the controller held it to,
//! `wrap(Φ − Ref_Φ − M(u_mod + u_search))` (the phase-delay loop converges Φ to
//! `Ref_Φ + M(u_GD + u_mod + u_search)`, and `M u_GD` is a multiple of 2π; docs/core.md).

use crate::config::PIEZO_TAPS;
use crate::geometry::{pistons_to_opd, wrap, N_BASE, N_TEL};
use std::f64::consts::PI;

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

/// Streaming POL reconstruction (one instance per exposure).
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
    /// Per baseline: the continuously unwrapped value `u` since the fringe order was last lost
    /// (rad, arbitrary multiple of 2π), `None` when lost.
    cont: [Option<f64>; N_BASE],
    /// Per baseline: the last `gd_window` values of `u + M·act + Ref_Φ` (the total phase the
    /// group delay averages, up to the unknown 2π multiple), newest at `ring_pos`.
    ring: Vec<[f64; N_BASE]>,
    ring_pos: usize,
    /// Consecutive good DITs in the ring, per baseline.
    ring_count: [usize; N_BASE],
    /// The 2π multiple that turns `u` into POL, once anchored on the group delay.
    offset: [Option<f64>; N_BASE],
    /// The baseline was anchored at least once.
    anchored_once: [bool; N_BASE],
    /// DITs since the command history was (re)filled.
    filled: usize,
    /// Re-anchorings made, per baseline.
    reanchors: [u32; N_BASE],
    /// Recent mean flux per beam (exponential average over DITs not dropped).
    mean_flux: [Option<f64>; N_TEL],
}

/// POL and residual of one DIT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolOutput {
    /// Pseudo-open-loop phase (rad, unwrapped); NaN while the fringe order is unknown: until the
    /// piezo history holds five recorded commands and the group-delay window (`gd_window` DITs)
    /// holds only good DITs since the last loss (gap, S/N below the threshold, missing row).
    pub pol: [f64; N_BASE],
    /// The modelled actuator phase `M·[FIR_piezo + FIR_DL]` subtracted (rad).
    pub actuator_phase: [f64; N_BASE],
}

impl PolReconstructor {
    /// A reconstruction with the actuator model, `R`, the S/N below which the fringe order
    /// counts as lost (`snr_gd` of the core) and the length of the group-delay average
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
            cont: [None; N_BASE],
            ring: vec![[0.0; N_BASE]; gd_window],
            ring_pos: 0,
            ring_count: [0; N_BASE],
            offset: [None; N_BASE],
            anchored_once: [false; N_BASE],
            filled: 0,
            reanchors: [0; N_BASE],
            mean_flux: [None; N_TEL],
        }
    }

    /// Times the fringe order was re-anchored with the group delay, per baseline (the first
    /// anchoring excluded).
    pub fn reanchors(&self) -> [u32; N_BASE] {
        self.reanchors
    }

    fn lose(&mut self, b: usize) {
        self.cont[b] = None;
        self.offset[b] = None;
        self.ring_count[b] = 0;
    }

    /// The next DIT.
    pub fn push(&mut self, x: &PolInput) -> PolOutput {
        let rad_per_m = 2.0 * PI / (self.model.lambda0_um * 1e-6);
        // The delay lines of this DIT enter the history first: the phase sees DL_{n−d}.
        let n = self.dl_history.len();
        self.dl_history.copy_within(0..n - 1, 1);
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
        let history_ok = self.filled >= PIEZO_TAPS;
        let mut pol = [f64::NAN; N_BASE];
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
        self.ring_pos = (self.ring_pos + 1) % self.gd_window;
        for (b, &(i, j)) in crate::geometry::BASELINES.iter().enumerate() {
            let good = history_ok
                && beam_ok[i]
                && beam_ok[j]
                && !x.after_gap
                && x.phi[b].is_finite()
                && x.snr[b] >= self.snr_threshold;
            if !good {
                self.lose(b);
                continue;
            }
            let w = wrap(x.phi[b] - actuator_phase[b] - x.ref_phi[b]);
            if !w.is_finite() {
                // A NaN recorded delay-line position in the history: the order is lost, and
                // kept out of the continuity, which would otherwise stay NaN for good.
                self.lose(b);
                continue;
            }
            // Continuity with the previous DIT (steps below π per DIT).
            let u = match self.cont[b] {
                Some(prev) => w + 2.0 * PI * ((prev - w) / (2.0 * PI)).round(),
                None => w,
            };
            self.cont[b] = Some(u);
            self.ring[self.ring_pos][b] = u + actuator_phase[b] + x.ref_phi[b];
            self.ring_count[b] = (self.ring_count[b] + 1).min(self.gd_window);
            if self.offset[b].is_none()
                && self.ring_count[b] == self.gd_window
                && x.psi_valid
                && x.psi[b].is_finite()
            {
                // Ψ averages the last `gd_window` DITs: compare it with the mean total phase
                // of the same DITs (a modulation step inside the window moves both alike).
                let mean = self.ring.iter().map(|r| r[b]).sum::<f64>() / self.gd_window as f64;
                let k = ((self.r_factor * x.psi[b] - mean) / (2.0 * PI)).round();
                self.offset[b] = Some(2.0 * PI * k);
                if self.anchored_once[b] {
                    self.reanchors[b] += 1;
                }
                self.anchored_once[b] = true;
            }
            if let Some(off) = self.offset[b] {
                pol[b] = u + off;
            }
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
        PolOutput {
            pol,
            actuator_phase,
        }
    }
}

/// The residual phase against the controller's set point, `wrap(Φ − Ref_Φ − M(u_mod +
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

    fn model() -> ActuatorPhaseModel {
        ActuatorPhaseModel {
            piezo_taps: [[0.5, 4.0, 8.0, 4.0, 1.0]; N_TEL],
            dl_delay: 2,
            lambda0_um: 2.2,
        }
    }

    /// A closed loop in the phase domain: the atmosphere drifts by many fringes, the
    /// "controller" is a crude proportional command with 2π jumps; Φ = atm + actuators wrapped.
    /// `change` alters what the reconstruction is given at a DIT (the loop itself runs on).
    /// Returns, per DIT, the POL and the true atmospheric OPD (rad).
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
        let mut out = Vec::with_capacity(n_dits);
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
            out.push((rec.push(&x).pol, pistons_to_opd(&atm_p)));
            for b in 0..N_TEL {
                hist[b].copy_within(0..PIEZO_TAPS - 1, 1);
                hist[b][0] = volts[b];
            }
        }
        out
    }

    /// POL must give back the atmosphere up to one constant multiple of 2π.
    #[test]
    fn pol_recovers_a_drifting_atmosphere_through_jumps() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let mut offset: Option<[f64; N_BASE]> = None;
        for (n, (pol, truth)) in closed_loop(&mut rec, 3000, |_, _| {}).iter().enumerate() {
            // Five commands for the piezo history, then a full group-delay window.
            if n < PIEZO_TAPS + 39 {
                assert!(pol.iter().all(|p| p.is_nan()), "DIT {n}");
                continue;
            }
            let off = *offset.get_or_insert(std::array::from_fn(|b| pol[b] - truth[b]));
            for b in 0..N_BASE {
                let k = off[b] / (2.0 * PI);
                assert!((k - k.round()).abs() < 1e-9, "offset not a multiple of 2π");
                assert!(
                    (pol[b] - truth[b] - off[b]).abs() < 1e-9,
                    "DIT {n} baseline {b}: {} vs {}",
                    pol[b] - off[b],
                    truth[b]
                );
            }
        }
        assert_eq!(rec.reanchors(), [0; N_BASE]);
    }

    /// NaN recorded commands (10 rows of `PIEZO_DL_OFFSET`) and NaN delay-line positions (3
    /// rows of `VLTI_DL_OFFSET`) lose the fringe order as a missing row does — and only for as
    /// long as the piezo history and the group-delay window need to refill: the POL is back,
    /// re-anchored, within 5 + 40 DITs (+ the DL delay) and equals the atmosphere again.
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
        assert!(
            back(1010) <= 1010 + PIEZO_TAPS + 40,
            "back at {}",
            back(1010)
        );
        assert!(out[2004].0.iter().any(|p| p.is_nan()));
        assert!(back(2003) <= 2003 + 3 + 40, "back at {}", back(2003));
        for (n, (pol, truth)) in out.iter().enumerate().skip(2100) {
            for b in 0..N_BASE {
                let k = (pol[b] - truth[b]) / (2.0 * PI);
                assert!(
                    (k - k.round()).abs() < 1e-9,
                    "DIT {n} baseline {b}: off by {k} fringes"
                );
            }
        }
        assert!(rec.reanchors().iter().all(|&r| r >= 1));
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

    #[test]
    fn reanchors_with_the_group_delay_after_a_gap() {
        let m = ActuatorPhaseModel {
            piezo_taps: [[0.0; PIEZO_TAPS]; N_TEL],
            dl_delay: 0,
            lambda0_um: 2.2,
        };
        let mut rec = PolReconstructor::new(m, 23.5, 2.0, 40);
        let mut x = PolInput {
            phi: [0.0; N_BASE],
            ref_phi: [0.0; N_BASE],
            psi: [0.0; N_BASE],
            psi_valid: true,
            snr: [30.0; N_BASE],
            piezo_volts: Some([0.0; N_TEL]),
            dl_m: [0.0; N_TEL],
            after_gap: false,
            flux: [1000.0; N_TEL],
        };
        for _ in 0..60 {
            let out = rec.push(&x);
            assert!(out.pol.iter().all(|p| p.is_nan() || p.abs() < 1e-12));
        }
        // During the gap the phase moved by 3 fringes + 0.4 rad; Ψ says so once its window
        // holds only DITs after the gap.
        let true_phase = 3.0 * 2.0 * PI + 0.4;
        x.phi = [wrap(true_phase); N_BASE];
        x.psi = [true_phase / 23.5 + 0.02; N_BASE];
        x.after_gap = true;
        let out = rec.push(&x);
        assert!(
            out.pol.iter().all(|p| p.is_nan()),
            "order unknown right after the gap"
        );
        x.after_gap = false;
        let mut last = [f64::NAN; N_BASE];
        for _ in 0..40 {
            last = rec.push(&x).pol;
        }
        for b in 0..N_BASE {
            assert!((last[b] - true_phase).abs() < 1e-12, "{}", last[b]);
        }
        assert_eq!(rec.reanchors(), [1; N_BASE]);
    }
}
