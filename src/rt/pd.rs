//! Phase-delay controller (Sect. "sec:control3"): an asymptotic Kalman filter on AR(30) states.
//!
//! Per baseline, a state `x̂` of the last 30 values of the disturbance in companion form
//! (`A_V` with first row `v_1..v_30`, `B_V = C_V = e_1`, Sect. "sec:eqState"). Each DIT:
//! - predict `x̂_{n|n−1} = A_V x̂_{n−1}` (Eq. "eq:stateEstim");
//! - innovation `ε = Ref_Φ − Φ + M C_P x_P − C_V x̂_{n|n−1}` (Eq. "eq:varpd"), wrapped to
//!   `[−π, π)`, weighted `ε' = I_PD⁶ ε` (Eq. "eq:eI6");
//! - update `x̂_n = A_V x̂_{n−1} + G_PD ε'` (Eq. "eq:G") with the asymptotic Kalman gain;
//! - command `u_PD = M† C_V A_V^{n_DIT} x̂` (Eq. "eq:ucompd").
//!
//! The paper's signs in the innovation and in the observation equation (Eq. "eq:erOPD",
//! `Φ = M C_P x_P − C_V x_V + w + Ref`) cancel: `x̂` estimates the OPD the actuators must add,
//! and is kept as written. Because the innovation removes the modelled actuator contribution
//! `M C_P x_P`, the filter sees the pseudo-open-loop disturbance: GD jumps, search and modulation
//! do not disturb it.

use crate::config::AR_ORDER;
use crate::geometry::{opd_to_pistons, wrap, N_BASE, N_TEL};
use crate::ident::ar::{dot, predict_first};
use nalgebra::{Matrix6, Vector6};
use serde::{Deserialize, Serialize};

/// The fixed model of the controller: AR rows, Kalman gains, prediction horizon.
#[derive(Debug, Clone, PartialEq)]
pub struct PdModel {
    /// First row `v_1..v_30` of `A_V` per baseline.
    pub v: [[f64; AR_ORDER]; N_BASE],
    /// Asymptotic Kalman gain `G_PD` per baseline.
    pub gain: [[f64; AR_ORDER]; N_BASE],
    /// Prediction horizon n_DIT.
    pub n_dit: usize,
}

/// State of the controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PdState {
    /// `x̂` per baseline (newest first).
    pub x_hat: [[f64; AR_ORDER]; N_BASE],
}

impl Default for PdState {
    fn default() -> Self {
        PdState {
            x_hat: [[0.0; AR_ORDER]; N_BASE],
        }
    }
}

/// Output of one PD step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PdOutput {
    /// Wrapped innovation `ε` before weighting (rad).
    pub innovation: [f64; N_BASE],
    /// `C_V A_V^{n_DIT} x̂` per baseline (rad): the OPD command in OPD space.
    pub kalman_opd: [f64; N_BASE],
    /// `u_PD = M† C_V A_V^{n_DIT} x̂` per beam (rad).
    pub u_pd: [f64; N_TEL],
}

impl PdState {
    /// One DIT. `actuator_opd` is `M C_P x_P`, the modelled actuator phase on each baseline.
    pub fn step(
        &mut self,
        model: &PdModel,
        ref_phi: &[f64; N_BASE],
        phi: &[f64; N_BASE],
        actuator_opd: &[f64; N_BASE],
        i_pd6: &Matrix6<f64>,
    ) -> PdOutput {
        let mut out = PdOutput::default();
        let mut eps = Vector6::zeros();
        let mut predicted = [0.0; N_BASE];
        for b in 0..N_BASE {
            predicted[b] = dot(&model.v[b], &self.x_hat[b]);
            let e = wrap(ref_phi[b] - phi[b] + actuator_opd[b] - predicted[b]);
            // A non-finite measurement (weight 0) must not reach I_PD⁶: 0·NaN = NaN.
            let e = if e.is_finite() { e } else { 0.0 };
            out.innovation[b] = e;
            eps[b] = e;
        }
        let e1 = i_pd6 * eps;
        for b in 0..N_BASE {
            // x̂_n = A_V x̂_{n−1} + G ε': the companion shift and the update in one backward
            // pass (no memmove).
            let x = &mut self.x_hat[b];
            let g = &model.gain[b];
            for k in (1..AR_ORDER).rev() {
                x[k] = x[k - 1] + g[k] * e1[b];
            }
            x[0] = predicted[b] + g[0] * e1[b];
            out.kalman_opd[b] = predict_first(&model.v[b], x, model.n_dit);
        }
        out.u_pd = opd_to_pistons(&out.kalman_opd);
        out
    }

    /// The command for the current state without a new measurement (a coasting controller).
    pub fn command(&self, model: &PdModel) -> [f64; N_TEL] {
        let mut k = [0.0; N_BASE];
        for b in 0..N_BASE {
            k[b] = predict_first(&model.v[b], &self.x_hat[b], model.n_dit);
        }
        opd_to_pistons(&k)
    }
}
