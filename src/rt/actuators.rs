//! Actuators: piezo FIR history, range clip, delay-line offload (DESIGN.md §4 item 12 and
//! "Piezo model").
//!
//! The controller works in radians of phase per beam. The piezo contributes
//! `Φ_piezo,n = Σ_{k=1..5} (a_k/G) u_piezo,n−k` (normalised taps of Table "tb:gain": the model
//! `C_P x_P` of Eq. "eq:erOPD", `x_P` the last five commands). The VLTI delay lines take the slow
//! part and the fringe search: `DL_n = DL_{n−1} + k_off·u_piezo,n−1 + Δu_search,n`,
//! `u_piezo,n = clip(u_n − DL_n)`, with a pure delay of `d` DIT before a delay-line move is seen in
//! the phase. (DESIGN.md §4 item 12 writes only the offload term; sending the search increment to
//! the delay lines keeps the piezo within its 60 µm while the sawtooth sweeps tens of µm, as the
//! paper's delay lines do in Fig. "fig:loss".) Commands are recorded in volts,
//! `u_piezo / G_piezo`, and delay-line offsets in metres.

use crate::config::PIEZO_TAPS;
use crate::geometry::N_TEL;
use serde::{Deserialize, Serialize};

/// Fixed actuator parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct ActuatorModel {
    /// Normalised taps `a_k / G` per beam.
    pub normalised_taps: [[f64; PIEZO_TAPS]; N_TEL],
    /// Static gains `G_piezo` (rad/V).
    pub gain: [f64; N_TEL],
    /// Half range of the piezo, rad.
    pub half_range: f64,
    /// Offload gain per DIT (0 when disabled).
    pub k_off: f64,
    /// Delay-line pure delay (DIT).
    pub dl_delay: usize,
}

/// State of the actuators.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActuatorState {
    /// Last five piezo commands per beam (rad), newest first.
    pub piezo_history: [[f64; PIEZO_TAPS]; N_TEL],
    /// Delay-line offsets per beam (rad), newest first, `dl_delay + 1` entries.
    pub dl_history: Vec<[f64; N_TEL]>,
}

impl ActuatorState {
    /// At rest.
    pub fn new(model: &ActuatorModel) -> ActuatorState {
        ActuatorState {
            piezo_history: [[0.0; PIEZO_TAPS]; N_TEL],
            dl_history: vec![[0.0; N_TEL]; model.dl_delay + 1],
        }
    }

    /// Advance the delay lines to this DIT: `DL_n = DL_{n−1} + k_off·u_piezo,n−1`.
    pub fn advance_delay_lines(&mut self, model: &ActuatorModel) -> [f64; N_TEL] {
        let mut dl = self.dl_history[0];
        for t in 0..N_TEL {
            dl[t] += model.k_off * self.piezo_history[t][0];
        }
        let n = self.dl_history.len();
        self.dl_history.copy_within(0..n - 1, 1);
        self.dl_history[0] = dl;
        dl
    }

    /// Add to this DIT's delay-line offsets (the fringe search drives the delay lines).
    pub fn add_to_delay_lines(&mut self, delta: &[f64; N_TEL]) {
        for t in 0..N_TEL {
            self.dl_history[0][t] += delta[t];
        }
    }

    /// This DIT's delay-line offsets (rad).
    pub fn delay_lines(&self) -> [f64; N_TEL] {
        self.dl_history[0]
    }

    /// Modelled actuator phase on each beam for the current DIT (rad): the piezo FIR of the past
    /// commands plus the delayed delay-line offset.
    pub fn actuator_phase(&self, model: &ActuatorModel) -> [f64; N_TEL] {
        let dl = self.dl_history[model.dl_delay];
        let mut out = [0.0; N_TEL];
        for t in 0..N_TEL {
            let fir: f64 = model.normalised_taps[t]
                .iter()
                .zip(self.piezo_history[t].iter())
                .map(|(a, u)| a * u)
                .sum();
            out[t] = fir + dl[t];
        }
        out
    }

    /// Apply the total command of this DIT: `u_piezo = clip(u − DL_n)`; returns
    /// (u_piezo, clipped flags).
    pub fn command(
        &mut self,
        model: &ActuatorModel,
        u: &[f64; N_TEL],
    ) -> ([f64; N_TEL], [bool; N_TEL]) {
        let dl = self.dl_history[0];
        let mut up = [0.0; N_TEL];
        let mut clipped = [false; N_TEL];
        for t in 0..N_TEL {
            let raw = u[t] - dl[t];
            up[t] = raw.clamp(-model.half_range, model.half_range);
            clipped[t] = up[t] != raw;
            let h = &mut self.piezo_history[t];
            h.copy_within(0..PIEZO_TAPS - 1, 1);
            h[0] = up[t];
        }
        (up, clipped)
    }
}
