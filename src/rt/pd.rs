//! Phase-delay controller (Sect. "sec:control3"): a Kalman filter on AR(30) states, with the
//! paper's asymptotic gain or the time-varying gain of its conclusion.
//!
//! Per baseline, a state `x̂` of the last 30 values of the disturbance in companion form
//! (`A_V` with first row `v_1..v_30`, `B_V = C_V = e_1`, Sect. "sec:eqState"). Each DIT:
//! - predict `x̂_{n|n−1} = A_V x̂_{n−1}` (Eq. "eq:stateEstim");
//! - innovation `ε = Ref_Φ − Φ + M C_P x_P − C_V x̂_{n|n−1}` (Eq. "eq:varpd"), wrapped to
//!   `[−π, π)`, weighted `ε' = I_PD⁶ ε` (Eq. "eq:eI6");
//! - update `x̂_n = A_V x̂_{n−1} + G_PD ε'` (Eq. "eq:G");
//! - command `u_PD = M† C_V A_V^{n_DIT} x̂` (Eq. "eq:ucompd").
//!
//! The paper's signs in the innovation and in the observation equation (Eq. "eq:erOPD",
//! `Φ = M C_P x_P − C_V x_V + w + Ref`) cancel: `x̂` estimates the OPD the actuators must add,
//! and is kept as written. Because the innovation removes the modelled actuator contribution
//! `M C_P x_P`, the filter sees the pseudo-open-loop disturbance: GD jumps, search and modulation
//! do not disturb it.
//!
//! # The gain
//!
//! [`PdController::Asymptotic`] (the paper's, Sect. "sec:kalFilter"): `G_PD` is the asymptotic
//! Kalman gain of the algebraic Riccati equation with the configured `σ_v²`, `Σ_w`, fixed for the
//! exposure (DESIGN.md §4 item 11).
//!
//! [`PdController::TimeVarying`] (the paper's suggested improvement, Sect. "Have we reached the
//! ultimate accuracy?", DESIGN.md §4 end): per baseline the covariance is propagated every DIT
//! with the equation of state and updated with that DIT's measured phase variance
//! `σ_w² = Var Φ_b` (Eq. "eq:varPhi", the 5-DIT estimate the weights use):
//!
//! - `Σ⁻ = A_V Σ A_Vᵀ + σ_v² e₁e₁ᵀ` — in `O(n²)`: for a companion matrix `(A Σ Aᵀ)_{ij} =
//!   Σ_{i−1,j−1}` for `i, j ≥ 1`, the first row is `(vᵀΣv, (Σv)_0, …, (Σv)_{n−2})`;
//! - `K = Σ⁻e₁ / (e₁ᵀΣ⁻e₁ + σ_w²)`;
//! - `Σ = (I − K e₁ᵀ) Σ⁻ (I − K e₁ᵀ)ᵀ + σ_w² K Kᵀ` (the Joseph form, a sum of positive
//!   semi-definite terms), computed on the lower triangle and mirrored, so that `Σ` stays
//!   exactly symmetric and positive semi-definite.
//!
//! A DIT whose `Var Φ_b` is `+∞` (start-up windows), not finite or not positive, or whose row of
//! `I_PD⁶` is zero (rank 0, a telescope flagged lost: `ε'_b = 0` whatever was measured) brings no
//! information: `Σ = Σ⁻`, gain 0, the state coasts on the model. (Updating `Σ` on such DITs with
//! the baseline's finite Var Φ made the filter confident about states it had only coasted: in a
//! re-run where the flux of all beams drops to a quarter — which flags the telescopes lost for
//! ≈ 1 s — the time-varying filter then reached 550 nm where the asymptotic one reached 200 nm.) The filter starts from
//! the asymptotic solution of the configured `σ_v²`, `Σ_w`: the stored (filtered) covariance is
//! `Σ₀ = (I − G e₁ᵀ) Σ∞ (Joseph form)`, so the first prediction is `Σ∞` itself and, with
//! `Var Φ = Σ_w` every DIT, the gain is the asymptotic gain from the first DIT on. If a model
//! with roots outside the unit circle drives `Σ` to overflow, the baseline's covariance restarts
//! from `Σ₀`.
//!
//! # Closure consistency
//!
//! The disturbance is an OPD of pistons (Eq. "eq:Mmatrix"), so its estimate belongs to the range
//! of `M`. `I_PD⁶` keeps only that part of the innovations, which leaves the part of the six
//! states outside the range of `M` without any measurement: where the baselines' models differ
//! (an AR(30) fitted per baseline) the dynamics move the estimate out of it, nothing brings it
//! back, and the unit root of `A_V` (`Σ v_i = 1`) integrates it until the innovation wraps. With
//! six fitted models on a re-run at τ0 = 4 ms the residual was then 261 nm against 220 nm for
//! the random walk, although the same models run closure-consistently reach 174 nm (and 150 nm
//! predicting the noiseless disturbance open loop). So, where the models or gains differ,
//! every lag of the six states that the prediction or the command reads (one for the random
//! walk, all thirty for a fitted AR(30)) is projected after the update onto the OPDs of
//! pistons within each connected component of the tracked-baseline graph that has at least
//! three telescopes: with `M M† = M Mᵀ/4` at full rank, on the triangle's three baselines in a
//! three-telescope mode. A baseline to a telescope outside such a component (a lost telescope)
//! coasts on its own state, as DESIGN.md §4.7 asks, and is projected again once its telescope
//! is joined. The covariances of the time-varying filter stay per baseline. A model common to
//! all baselines with a common fixed gain (the asymptotic random walk with one variance for
//! all baselines, what the simulator runs) keeps the states consistent by itself, and is not
//! projected.
//!
//! `I_PD⁶` still weights and projects the innovations, as in the asymptotic filter; the
//! time-varying gain uses the baseline's own `Var Φ`, not the (smaller) variance of the projected
//! innovation — a baseline below threshold whose error `I_PD⁶` reconstructs from the others is
//! therefore corrected with the gain of its own S/N.

use super::weighting::Projections;
use crate::config::{PdController, AR_ORDER};
use crate::geometry::{opd_to_pistons, wrap, BASELINES, N_BASE, N_TEL};
use crate::ident::ar::dot;
use nalgebra::Vector6;
use serde::{Deserialize, Serialize};
use wide::f64x2;

/// A 30 × 30 covariance matrix of one baseline's AR(30) state, row-major.
pub type Covariance = [[f64; AR_ORDER]; AR_ORDER];

/// The fixed model of the controller: AR rows, Kalman gains, prediction horizon.
#[derive(Debug, Clone, PartialEq)]
pub struct PdModel {
    /// First row `v_1..v_30` of `A_V` per baseline.
    pub v: [[f64; AR_ORDER]; N_BASE],
    /// Asymptotic Kalman gain `G_PD` per baseline (the time-varying controller starts from it).
    pub gain: [[f64; AR_ORDER]; N_BASE],
    /// Prediction horizon n_DIT.
    pub n_dit: usize,
    /// `C_V A_V^{n_DIT}` per baseline ([`horizon_row`] of `v` and `n_dit`, made with them by
    /// `Core::new`): the n_DIT-step prediction of Eq. "eq:ucompd" as one dot product with `x̂`.
    /// (It rounds differently from n_DIT chained predictions, except for the random walk, where
    /// both are `x̂₁` exactly.)
    pub(super) horizon: [[f64; AR_ORDER]; N_BASE],
    /// Which gain the controller uses.
    pub controller: PdController,
    /// AR innovation variance σ_v² per baseline (rad²), propagated by the time-varying filter.
    pub sigma_v2: [f64; N_BASE],
    /// Initial filtered covariance `Σ₀` per baseline of the time-varying filter (`None` for the
    /// asymptotic controller).
    pub initial_covariance: Option<Box<[Covariance; N_BASE]>>,
    /// The leading lags of the six states projected onto the OPDs of pistons after each update
    /// (see the module documentation, "Closure consistency"); 0: none. Set by `Core::new`
    /// ([`PdModel::consistent_lags`]).
    pub(super) consistent_lags: usize,
    /// How many leading lags of `x̂` the prediction `v·x̂` and the command read
    /// ([`PdModel::read_lags`]): the dot products stop there.
    pub(super) read_lags: usize,
}

impl PdModel {
    /// The leading lags of `x̂` that `v` or the horizon row touch for some baseline (one for
    /// the random walk, thirty for a fitted AR(30)), rounded up to a multiple of four below
    /// 28: [`dot`] then adds the same products in the same partial sums as over all thirty
    /// lags (the others are zeros), so the prediction and the command do not change.
    pub(super) fn read_lags(
        v: &[[f64; AR_ORDER]; N_BASE],
        horizon: &[[f64; AR_ORDER]; N_BASE],
    ) -> usize {
        let read = read_support(v, horizon);
        const { assert!(AR_ORDER % 4 == 2, "dot's tail is the last two lags") };
        if read <= AR_ORDER - 2 {
            read.next_multiple_of(4)
        } else {
            AR_ORDER
        }
    }

    /// How many leading lags of the states must be kept closure-consistent: none where the six
    /// baselines share one model and one fixed gain (a consistent state then stays consistent:
    /// the update adds the same gain times the consistent `ε'`); otherwise the lags that the
    /// prediction `v·x̂` or the command `C_V A_V^{n_DIT} x̂` read — one for the random walk,
    /// thirty for a fitted AR(30). The lags beyond are never read (they only feed lags beyond).
    pub(super) fn consistent_lags(
        v: &[[f64; AR_ORDER]; N_BASE],
        gain: &[[f64; AR_ORDER]; N_BASE],
        horizon: &[[f64; AR_ORDER]; N_BASE],
        controller: PdController,
    ) -> usize {
        let differ = controller == PdController::TimeVarying
            || (1..N_BASE).any(|b| v[b] != v[0] || gain[b] != gain[0]);
        if !differ {
            return 0;
        }
        read_support(v, horizon)
    }
}

/// The leading lags that `v` or the horizon row touch for some baseline: what the prediction
/// and the command read.
fn read_support(v: &[[f64; AR_ORDER]; N_BASE], horizon: &[[f64; AR_ORDER]; N_BASE]) -> usize {
    (0..N_BASE)
        .map(|b| support(&v[b]).max(support(&horizon[b])))
        .max()
        .unwrap_or(0)
}

/// The lags up to the last non-zero coefficient of `row`.
fn support(row: &[f64; AR_ORDER]) -> usize {
    row.iter().rposition(|&c| c != 0.0).map_or(0, |i| i + 1)
}

/// The baselines inside connected components of three telescopes or more, where an OPD vector
/// has closures to keep (a component of two telescopes has one baseline and no closure).
struct Closures {
    /// Per baseline: `1/n` of its component of `n ≥ 3` telescopes, or 0 outside them.
    inv_size: [f64; N_BASE],
}

impl Closures {
    fn new(component: &[usize; N_TEL]) -> Closures {
        let size = |t: usize| component.iter().filter(|&&c| c == component[t]).count();
        Closures {
            inv_size: std::array::from_fn(|b| {
                let (i, j) = BASELINES[b];
                if component[i] == component[j] && size(i) >= 3 {
                    1.0 / size(i) as f64
                } else {
                    0.0
                }
            }),
        }
    }

    /// The least-squares OPDs of pistons of each component, `M_c M_cᵀ/n_c` on its baselines
    /// (`M M† = M Mᵀ/4` at full rank); the other baselines are left as they are.
    fn project(&self, opd: &mut [f64; N_BASE]) {
        let mut pistons = [0.0; N_TEL];
        for (b, &(i, j)) in BASELINES.iter().enumerate() {
            let x = opd[b] * self.inv_size[b];
            pistons[j] += x;
            pistons[i] -= x;
        }
        for (b, &(i, j)) in BASELINES.iter().enumerate() {
            if self.inv_size[b] > 0.0 {
                opd[b] = pistons[j] - pistons[i];
            }
        }
    }
}

/// `e₁ᵀ A_V^n` for the companion matrix of the AR row `v` (first row `v`, ones below the
/// diagonal): row by row, `(r A)_j = r_1 v_j + r_{j+1}`, with `r_{31} = 0`.
pub fn horizon_row(v: &[f64; AR_ORDER], n: usize) -> [f64; AR_ORDER] {
    let mut r = [0.0; AR_ORDER];
    r[0] = 1.0;
    for _ in 0..n {
        let r1 = r[0];
        for j in 0..AR_ORDER {
            let next = if j + 1 < AR_ORDER { r[j + 1] } else { 0.0 };
            r[j] = r1 * v[j] + next;
        }
    }
    r
}

/// State of the time-varying filter: the filtered covariance and the last gain, per baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TimeVaryingState {
    /// `Σ_{n|n}` per baseline, after this DIT's update.
    pub sigma: [Covariance; N_BASE],
    /// The gain `K` used at the last DIT (0 where that DIT's `Var Φ` was unusable). Informative:
    /// the next DIT recomputes it from `sigma`.
    pub gain: [[f64; AR_ORDER]; N_BASE],
}

/// State of the controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PdState {
    /// `x̂` per baseline (newest first).
    pub x_hat: [[f64; AR_ORDER]; N_BASE],
    /// The covariances of the time-varying controller (`None` for the asymptotic one; absent
    /// from snapshots written by the asymptotic controller, so their text is unchanged).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_varying: Option<Box<TimeVaryingState>>,
}

impl Default for PdState {
    fn default() -> Self {
        PdState {
            x_hat: [[0.0; AR_ORDER]; N_BASE],
            time_varying: None,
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

/// The filtered covariance `Σ₀ = (I − G e₁ᵀ) Σ∞ (I − G e₁ᵀ)ᵀ + σ_w² G Gᵀ` that makes the first
/// prediction `A Σ₀ Aᵀ + σ_v² e₁e₁ᵀ` equal to the asymptotic `Σ∞` (the Riccati equation), with
/// `G = Σ∞e₁ / (Σ∞₀₀ + σ_w²)`. `sigma_inf` is the prediction covariance of
/// [`crate::ident::riccati::kalman_gain_ar`].
pub fn filtered_from_prediction(sigma_inf: &Covariance, sigma_w2: f64) -> Covariance {
    let mut s = *sigma_inf;
    let mut gain = [0.0; AR_ORDER];
    joseph_update(&mut s, sigma_w2, &mut gain);
    s
}

/// One DIT of the time-varying Kalman covariance: `Σ ← A Σ Aᵀ + σ_v² e₁e₁ᵀ` (companion `A` of
/// first row `v`, in `O(n²)`), then, when `sigma_w2` is finite and positive, the gain
/// `K = Σ⁻e₁ / (Σ⁻₀₀ + σ_w²)` into `gain` and the Joseph-form update of `Σ`; otherwise `gain = 0`
/// and `Σ = Σ⁻`. `sigma` is the filtered covariance of the previous DIT on entry and of this DIT
/// on return. Allocation-free.
pub fn kalman_covariance_step(
    sigma: &mut Covariance,
    v: &[f64; AR_ORDER],
    sigma_v2: f64,
    sigma_w2: f64,
    gain: &mut [f64; AR_ORDER],
) {
    propagate(sigma, v, sigma_v2);
    if sigma_w2.is_finite() && sigma_w2 > 0.0 {
        joseph_update(sigma, sigma_w2, gain);
    } else {
        *gain = [0.0; AR_ORDER];
    }
}

/// `Σ ← A Σ Aᵀ + σ_v² e₁e₁ᵀ` for the companion matrix of `v`, `Σ` symmetric.
fn propagate(sigma: &mut Covariance, v: &[f64; AR_ORDER], sigma_v2: f64) {
    const N: usize = AR_ORDER;
    // r = Σ v (Σ symmetric: row i of Σ dotted with v is (Σv)_i).
    let mut r = [0.0; N];
    for (ri, row) in r.iter_mut().zip(sigma.iter()) {
        *ri = dot(row, v);
    }
    let s = dot(&r, v);
    // Shift down-right in place, from the bottom-right corner.
    for i in (1..N).rev() {
        let (upper, lower) = sigma.split_at_mut(i);
        let src = &upper[i - 1];
        let dst = &mut lower[0];
        dst[1..N].copy_from_slice(&src[0..N - 1]);
    }
    sigma[0][0] = s + sigma_v2;
    for j in 1..N {
        sigma[0][j] = r[j - 1];
        sigma[j][0] = r[j - 1];
    }
}

/// `K = Σ⁻e₁ / (Σ⁻₀₀ + σ_w²)` and `Σ = (I − K e₁ᵀ) Σ⁻ (I − K e₁ᵀ)ᵀ + σ_w² K Kᵀ`:
/// element-wise `Σ_ij − K_i c_j − c_i K_j + (c_0 + σ_w²) K_i K_j` with `c = Σ⁻e₁`, on the lower
/// triangle, mirrored.
fn joseph_update(sigma: &mut Covariance, sigma_w2: f64, gain: &mut [f64; AR_ORDER]) {
    const N: usize = AR_ORDER;
    let mut c = [0.0; N];
    for (ci, row) in c.iter_mut().zip(sigma.iter()) {
        *ci = row[0];
    }
    let s = c[0] + sigma_w2;
    let inv = 1.0 / s;
    for (g, &ci) in gain.iter_mut().zip(c.iter()) {
        *g = ci * inv;
    }
    for i in 0..N {
        let (ki, ci) = (gain[i], c[i]);
        let ski = s * ki;
        for j in 0..=i {
            let x = sigma[i][j] - ki * c[j] - ci * gain[j] + ski * gain[j];
            sigma[i][j] = x;
            sigma[j][i] = x;
        }
    }
}

impl PdState {
    /// The state a core with this model starts from: `x̂ = 0` and, for the time-varying
    /// controller, the covariances `Σ₀` of the model.
    pub fn new(model: &PdModel) -> PdState {
        PdState {
            x_hat: [[0.0; AR_ORDER]; N_BASE],
            time_varying: model.initial_covariance.as_ref().map(|s0| {
                Box::new(TimeVaryingState {
                    sigma: **s0,
                    gain: model.gain,
                })
            }),
        }
    }

    /// Whether a (restored) state fits the model: the time-varying covariances are present
    /// exactly when the controller is time-varying, finite, with a non-negative diagonal.
    pub fn fits(&self, model: &PdModel) -> Result<(), String> {
        match (model.controller, &self.time_varying) {
            (PdController::Asymptotic, None) => Ok(()),
            (PdController::Asymptotic, Some(_)) => Err(
                "the snapshot holds time-varying Kalman covariances, the core's controller is asymptotic"
                    .into(),
            ),
            (PdController::TimeVarying, None) => Err(
                "the core's controller is time-varying, the snapshot has no Kalman covariances"
                    .into(),
            ),
            (PdController::TimeVarying, Some(tv)) => {
                for (b, s) in tv.sigma.iter().enumerate() {
                    if s.iter().flatten().any(|x| !x.is_finite())
                        || (0..AR_ORDER).any(|i| s[i][i] < 0.0)
                    {
                        return Err(format!(
                            "Kalman covariance of baseline {} is not finite or has a negative variance",
                            crate::geometry::BASELINE_NAMES[b]
                        ));
                    }
                }
                Ok(())
            }
        }
    }

    /// One DIT. `actuator_opd` is `M C_P x_P`, the modelled actuator phase on each baseline;
    /// `var_phi` the DIT's phase variances (rad², `+∞` while invalid), used by the time-varying
    /// controller only; `proj` the DIT's `I_PD⁶` and connected components (within those of
    /// three telescopes or more the states are kept closure-consistent: see the module
    /// documentation).
    pub fn step(
        &mut self,
        model: &PdModel,
        ref_phi: &[f64; N_BASE],
        phi: &[f64; N_BASE],
        actuator_opd: &[f64; N_BASE],
        var_phi: &[f64; N_BASE],
        proj: &Projections,
    ) -> PdOutput {
        let i_pd6 = &proj.i_pd6;
        let mut out = PdOutput::default();
        let mut eps = Vector6::zeros();
        let mut predicted = [0.0; N_BASE];
        let lags = model.read_lags;
        for b in 0..N_BASE {
            predicted[b] = dot(&model.v[b][..lags], &self.x_hat[b][..lags]);
            let e = wrap(ref_phi[b] - phi[b] + actuator_opd[b] - predicted[b]);
            // A non-finite measurement (weight 0) must not reach I_PD⁶: 0·NaN = NaN.
            let e = if e.is_finite() { e } else { 0.0 };
            out.innovation[b] = e;
            eps[b] = e;
        }
        let e1 = i_pd6 * eps;
        let mut tv = match model.controller {
            PdController::TimeVarying => self.time_varying.as_deref_mut(),
            PdController::Asymptotic => None,
        };
        for b in 0..N_BASE {
            let g: &[f64; AR_ORDER] = match tv.as_deref_mut() {
                Some(tv) => {
                    // A baseline whose row of I_PD⁶ is zero (rank 0, or a telescope flagged lost)
                    // receives no measurement this DIT: ε'_b = 0 whatever Φ_b says. Updating Σ
                    // with its Var Φ would make the filter confident about a state it coasted.
                    let measured = (0..N_BASE).any(|c| i_pd6[(b, c)] != 0.0);
                    let sigma_w2 = if measured { var_phi[b] } else { f64::INFINITY };
                    kalman_covariance_step(
                        &mut tv.sigma[b],
                        &model.v[b],
                        model.sigma_v2[b],
                        sigma_w2,
                        &mut tv.gain[b],
                    );
                    if !(tv.sigma[b][0][0].is_finite() && tv.gain[b][0].is_finite()) {
                        // Only a model with roots outside the unit circle gets here.
                        if let Some(s0) = &model.initial_covariance {
                            tv.sigma[b] = s0[b];
                        }
                        tv.gain[b] = [0.0; AR_ORDER];
                    }
                    &tv.gain[b]
                }
                None => &model.gain[b],
            };
            // x̂_n = A_V x̂_{n−1} + G ε': the companion shift (A_V x̂_{n−1} is the prediction
            // followed by x̂_{n−1} moved down one lag) and the update, as one element-wise pass
            // over a copy. Written in place as a backward pass, the loop was vectorised or
            // left scalar depending on how the rest of the crate happened to be compiled (18 M
            // instructions apart per minute of replay).
            let x = &mut self.x_hat[b];
            let mut shifted = [0.0; AR_ORDER];
            shifted[0] = predicted[b];
            shifted[1..].copy_from_slice(&x[..AR_ORDER - 1]);
            // In lanes of two, spelt out: LLVM unrolled the plain loop into 30 scalar updates.
            const _: () = assert!(
                AR_ORDER.is_multiple_of(2),
                "the state is updated two lags at a time"
            );
            let e = f64x2::splat(e1[b]);
            let lanes = x.chunks_exact_mut(2).zip(shifted.chunks_exact(2));
            for ((x, s), g) in lanes.zip(g.chunks_exact(2)) {
                let s = f64x2::from([s[0], s[1]]);
                let g = f64x2::from([g[0], g[1]]);
                x.copy_from_slice(&(s + g * e).to_array());
            }
        }
        if model.consistent_lags > 0 {
            let closures = Closures::new(&proj.component);
            for k in 0..model.consistent_lags {
                let mut lag: [f64; N_BASE] = std::array::from_fn(|b| self.x_hat[b][k]);
                closures.project(&mut lag);
                for b in 0..N_BASE {
                    self.x_hat[b][k] = lag[b];
                }
            }
        }
        for b in 0..N_BASE {
            out.kalman_opd[b] = dot(&model.horizon[b][..lags], &self.x_hat[b][..lags]);
        }
        out.u_pd = opd_to_pistons(&out.kalman_opd);
        out
    }

    /// The command for the current state without a new measurement (a coasting controller).
    pub fn command(&self, model: &PdModel) -> [f64; N_TEL] {
        let mut k = [0.0; N_BASE];
        let lags = model.read_lags;
        for b in 0..N_BASE {
            k[b] = dot(&model.horizon[b][..lags], &self.x_hat[b][..lags]);
        }
        opd_to_pistons(&k)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pistons_to_opd;
    use crate::ident::ar::predict_first;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The largest part of any of the first `lags` lags of the six states outside the OPDs of
    /// pistons.
    fn inconsistency(x: &[[f64; AR_ORDER]; N_BASE], lags: usize) -> f64 {
        (0..lags)
            .map(|k| {
                let lag: [f64; N_BASE] = std::array::from_fn(|b| x[b][k]);
                let p = pistons_to_opd(&opd_to_pistons(&lag));
                (0..N_BASE)
                    .map(|b| (lag[b] - p[b]).abs())
                    .fold(0.0, f64::max)
            })
            .fold(0.0, f64::max)
    }

    /// The prediction and the command read only the lags that `v` and the horizon touch, and
    /// give the same bits as the dot products over all thirty lags, whatever the support.
    #[test]
    fn reading_fewer_lags_changes_no_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for support in 0..=AR_ORDER {
            let mut v = [[0.0; AR_ORDER]; N_BASE];
            for row in &mut v {
                for c in &mut row[..support] {
                    *c = rng.random_range(-1.0..1.0);
                }
            }
            let horizon = std::array::from_fn(|b| horizon_row(&v[b], 2));
            let lags = PdModel::read_lags(&v, &horizon);
            assert!(
                lags >= support && lags <= AR_ORDER && (lags.is_multiple_of(4) || lags == AR_ORDER)
            );
            for _ in 0..50 {
                let x: [f64; AR_ORDER] = std::array::from_fn(|_| rng.random_range(-5.0..5.0));
                for b in 0..N_BASE {
                    for row in [&v[b], &horizon[b]] {
                        assert_eq!(
                            dot(&row[..lags], &x[..lags]).to_bits(),
                            dot(row, &x).to_bits(),
                            "support {support}, {lags} lags read"
                        );
                    }
                }
            }
        }
        let mut rw = [[0.0; AR_ORDER]; N_BASE];
        rw.iter_mut().for_each(|r| r[0] = 1.0);
        let h = std::array::from_fn(|b| horizon_row(&rw[b], 3));
        assert_eq!(
            PdModel::read_lags(&rw, &h),
            4,
            "the random walk reads one lag"
        );
    }

    /// Closure consistency: six different AR rows and gains, fed with OPDs of random-walk
    /// pistons plus noise through the equal-weight `I_PD⁶ = M M†`.
    /// - With the four telescopes joined, the lags that the prediction and the command read stay
    ///   OPDs of pistons (to rounding).
    /// - While telescope 4 is out (DITs 1000..1100: components {1, 2, 3} and {4}), the triangle
    ///   123 keeps its closure and the baselines to telescope 4 leave the OPDs of pistons (by
    ///   much more than rounding); the first DIT with all four joined brings them back.
    /// - Projecting all thirty lags instead of the two that are read gives the same commands
    ///   (to rounding): the lags beyond are never read.
    /// - With one row and one gain for all baselines the states stay consistent without any
    ///   projection, which is why `Core::new` does not ask for it then.
    #[test]
    fn states_are_kept_closure_consistent_within_components() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut m6 = nalgebra::Matrix6::zeros();
        for c in 0..N_BASE {
            let mut e = [0.0; N_BASE];
            e[c] = 1.0;
            let col = pistons_to_opd(&opd_to_pistons(&e));
            for r in 0..N_BASE {
                m6[(r, c)] = col[r];
            }
        }
        let rows = |differ: bool| -> ([[f64; AR_ORDER]; N_BASE], [[f64; AR_ORDER]; N_BASE]) {
            let mut v = [[0.0; AR_ORDER]; N_BASE];
            let mut g = [[0.0; AR_ORDER]; N_BASE];
            for b in 0..N_BASE {
                let a = if differ { 0.1 * b as f64 } else { 0.3 };
                // Σ v = 1: an integrated AR(1) of the differences, like a fitted model.
                v[b][0] = 1.0 + a;
                v[b][1] = -a;
                for k in 0..AR_ORDER {
                    g[b][k] =
                        (if differ { 0.5 + 0.05 * b as f64 } else { 0.5 }) * 0.8f64.powi(k as i32);
                }
            }
            (v, g)
        };
        for differ in [true, false] {
            let (v, gain) = rows(differ);
            let horizon = std::array::from_fn(|b| horizon_row(&v[b], 3));
            let model = PdModel {
                v,
                gain,
                n_dit: 3,
                horizon,
                controller: PdController::Asymptotic,
                sigma_v2: [0.01; N_BASE],
                initial_covariance: None,
                consistent_lags: PdModel::consistent_lags(
                    &v,
                    &gain,
                    &horizon,
                    PdController::Asymptotic,
                ),
                read_lags: PdModel::read_lags(&v, &horizon),
            };
            // The rows have two non-zero terms: the prediction and the command read two lags.
            let lags = model.consistent_lags;
            assert_eq!(lags, if differ { 2 } else { 0 });
            let all_lags = PdModel {
                consistent_lags: if differ { AR_ORDER } else { 0 },
                ..model.clone()
            };
            let mut st = PdState::new(&model);
            let mut st_all = PdState::new(&all_lags);
            let mut pistons = [0.0; N_TEL];
            let (mut worst_joined, mut worst_out, mut worst_triangle) = (0.0f64, 0.0f64, 0.0f64);
            let mut worst_commands = 0.0f64;
            for n in 0..3000 {
                for p in &mut pistons {
                    *p += rng.random_range(-0.05..0.05);
                }
                let opd = pistons_to_opd(&pistons);
                let phi: [f64; N_BASE] =
                    std::array::from_fn(|b| -opd[b] + rng.random_range(-0.1..0.1));
                let joined = !(1000..1100).contains(&n);
                let proj = Projections {
                    rank: if joined { 3 } else { 2 },
                    component: if joined { [0; N_TEL] } else { [0, 0, 0, 3] },
                    i_gd6: m6,
                    i_pd6: m6,
                    i_gd4: nalgebra::Matrix4::zeros(),
                };
                let step = |st: &mut PdState, model: &PdModel| {
                    st.step(
                        model,
                        &[0.0; N_BASE],
                        &phi,
                        &[0.0; N_BASE],
                        &[0.01; N_BASE],
                        &proj,
                    )
                };
                let out = step(&mut st, &model);
                let out_all = step(&mut st_all, &all_lags);
                for t in 0..N_TEL {
                    worst_commands = worst_commands.max((out.u_pd[t] - out_all.u_pd[t]).abs());
                }
                let e = inconsistency(&st.x_hat, lags.max(2));
                if joined {
                    worst_joined = worst_joined.max(e);
                } else {
                    worst_out = worst_out.max(e);
                    // Θ_123 = x_12 + x_23 − x_13 (baselines 0, 3, 1), every read lag.
                    for k in 0..lags.max(2) {
                        let x = |b: usize| st.x_hat[b][k];
                        worst_triangle = worst_triangle.max((x(0) + x(3) - x(1)).abs());
                    }
                }
            }
            assert!(
                worst_joined < 1e-9,
                "differ {differ}: {worst_joined} rad with the four telescopes joined"
            );
            assert!(
                worst_triangle < 1e-9,
                "differ {differ}: triangle 123 closure {worst_triangle} rad"
            );
            assert!(
                worst_commands < 1e-12,
                "differ {differ}: projecting all lags changes u_PD by {worst_commands} rad"
            );
            if differ {
                assert!(
                    worst_out > 1e-3,
                    "with telescope 4 out its baselines should drift: {worst_out}"
                );
            } else {
                assert!(worst_out < 1e-9, "one model and gain: {worst_out} rad");
            }
        }
    }

    /// `e₁ᵀ A_V^n · x̂` is the n-step prediction that `predict_first` builds step by step, and
    /// the closed forms hold: a random walk predicts its newest value, `v = (a, 0, …)` gives
    /// `aⁿ e₁`.
    #[test]
    fn horizon_row_is_the_n_step_prediction() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for n in 0..8 {
            for _ in 0..20 {
                let v: [f64; AR_ORDER] = std::array::from_fn(|_| rng.random_range(-0.3..0.3));
                let x: [f64; AR_ORDER] = std::array::from_fn(|_| rng.random_range(-2.0..2.0));
                let want = predict_first(&v, &x, n);
                let got = dot(&horizon_row(&v, n), &x);
                assert!(
                    (got - want).abs() <= 1e-13 * want.abs().max(1.0),
                    "n = {n}: {got} vs {want}"
                );
            }
        }
        let mut rw = [0.0; AR_ORDER];
        rw[0] = 1.0;
        assert_eq!(horizon_row(&rw, 3), rw);
        let mut ar1 = [0.0; AR_ORDER];
        ar1[0] = 0.5;
        let h = horizon_row(&ar1, 3);
        assert_eq!(h[0], 0.125);
        assert!(h[1..].iter().all(|&c| c == 0.0));
    }
}
