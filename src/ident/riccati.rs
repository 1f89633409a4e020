//! Discrete algebraic Riccati equation and the asymptotic Kalman gain of the phase-delay controller.
//!
//! Implements Sect. "sec:kalFilter": the steady-state prediction covariance
//!
//! `Σ∞ = A Σ∞ Aᵀ − A Σ∞ Cᵀ (C Σ∞ Cᵀ + Σ_w)⁻¹ C Σ∞ Aᵀ + Σ_v`
//!
//! and the gain `G_PD = Σ∞ Cᵀ (C Σ∞ Cᵀ + Σ_w)⁻¹` used in the update Eq. "eq:G", with `A = A_V`
//! (Sect. "sec:eqState"), `C = C_V = e_1ᵀ` (Eq. "eq:erOPD") and `Σ_v = σ_v² e_1 e_1ᵀ` since the
//! AR noise enters through `B_V = e_1` (Eq. "eq:state"); DESIGN.md "Asymptotic Kalman gain".
//!
//! The solver is the structure-preserving doubling algorithm (SDA-1 of Chu, Fan & Lin 2005) applied
//! to the dual (control-form) equation `X = Ãᵀ X (I + G̃ X)⁻¹ Ã + H̃` with `Ã = Aᵀ`,
//! `G̃ = Cᵀ Σ_w⁻¹ C`, `H̃ = Σ_v`. It was chosen over the Riccati difference iteration and over a
//! Schur method because:
//!
//! - it converges quadratically, ≈ `log2(1 / (1 − ρ))` iterations for a closed-loop spectral radius
//!   `ρ`, where the difference equation needs ≈ `1 / (1 − ρ)`: the fitted AR(30) models keep an
//!   eigenvalue at 1 (Σ v_i = 1) and at low S/N the closed loop sits close to it;
//! - it never inverts `A`, which is singular for the random walk of order 30 (29 eigenvalues at 0),
//!   where a symplectic-matrix Schur method would need a generalised (QZ) decomposition;
//! - it works on `n × n` matrices only (the Hamiltonian/symplectic methods on `2n × 2n`), which
//!   matters for the ≈ 4300 solves of a night's `fit-atmosphere`.
//!
//! In SDA the iterate `A_k` behaves like `F^{2^k}`, `F = A (I − G C)` the closed loop of the
//! prediction error; its vanishing is therefore the certificate that the solution found is the
//! stabilising one (a converged `H_k` with a non-vanishing `A_k` is a non-stabilising solution,
//! e.g. an undriven marginal mode).
//!
//! When the closed loop is nearly marginal SDA leaves residuals of 1e-10..1e-9; a Newton step
//! (a Stein equation, itself solved by doubling) then brings them back to rounding level.

use faer::linalg::matmul::matmul;
use faer::prelude::*;
use faer::{Accum, Mat, MatMut, MatRef, Side};

/// Doubling steps before giving up. Each step squares the closed loop, so 64 steps handle a
/// closed-loop spectral radius up to 1 − 1e-18: far beyond what `f64` can resolve.
const MAX_ITERATIONS: usize = 64;
/// Relative change of `H_k` (Frobenius) under which the iteration has converged. Convergence is
/// quadratic, so the next change would be ≈ its square: far below rounding.
const STEP_TOLERANCE: f64 = 1e-13;
/// `‖A_k‖_F / max(1, ‖A‖_F)` under which the closed loop is certified stable.
const VANISH_TOLERANCE: f64 = 1e-8;
/// Relative residual `‖lhs − rhs‖_F / ‖Σ‖_F` above which a converged solution is rejected.
pub const RESIDUAL_LIMIT: f64 = 1e-8;
/// Relative residual above which a Newton correction is tried after the doubling.
const REFINE_ABOVE: f64 = 1e-14;
/// Newton corrections tried at most (one normally suffices).
const MAX_NEWTON_STEPS: usize = 3;
/// Relative asymmetry tolerated in the input covariances (they are symmetrised before use).
const SYMMETRY_TOLERANCE: f64 = 1e-10;

/// Why [`solve_dare`] (or [`kalman_gain_ar`], [`solve_dare_general`]) failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RiccatiError {
    /// A matrix has the wrong shape (or the state is empty).
    #[error("{what} is {got:?} (rows, cols), expected {expected:?}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// Expected (rows, cols).
        expected: (usize, usize),
        /// Actual (rows, cols).
        got: (usize, usize),
    },
    /// An input contains NaN or ±∞.
    #[error("{what} contains a non-finite value")]
    NonFinite {
        /// Which argument.
        what: &'static str,
    },
    /// A covariance is not symmetric.
    #[error("{what} is not symmetric (relative asymmetry {asymmetry:.3e})")]
    NotSymmetric {
        /// Which argument.
        what: &'static str,
        /// `max|X − Xᵀ| / max|X|`.
        asymmetry: f64,
    },
    /// The process-noise covariance `Σ_v` has a negative eigenvalue.
    #[error("{what} is not positive semi-definite (smallest eigenvalue {min_eigenvalue:.3e})")]
    NotPositiveSemidefinite {
        /// Which argument.
        what: &'static str,
        /// Its smallest eigenvalue.
        min_eigenvalue: f64,
    },
    /// The measurement-noise covariance `Σ_w` is not positive definite. The doubling algorithm
    /// needs `Σ_w⁻¹`; a noiseless measurement is not a model of a fringe sensor.
    #[error("measurement-noise covariance Σ_w must be positive definite (got {value:.3e})")]
    MeasurementNoiseNotPositive {
        /// The scalar `Σ_w` (NaN when `Σ_w` is a matrix).
        value: f64,
    },
    /// The iteration did not settle within the iteration budget.
    #[error(
        "Riccati doubling did not converge after {iterations} iterations \
         (relative residual {relative_residual:.3e})"
    )]
    NotConverged {
        /// Doubling steps done.
        iterations: usize,
        /// Residual of the last iterate, `‖lhs − rhs‖_F / ‖Σ‖_F`.
        relative_residual: f64,
    },
    /// There is no stabilising solution: a mode on or outside the unit circle is not observable
    /// through `C`, or is not driven by `Σ_v` (the iterates either blow up or converge to a
    /// solution whose closed loop does not decay).
    #[error(
        "no stabilising Riccati solution ({reason}) after {iterations} iterations \
         (relative residual {relative_residual:.3e})"
    )]
    NoStabilisingSolution {
        /// What was seen.
        reason: &'static str,
        /// Doubling steps done.
        iterations: usize,
        /// Residual of the last finite iterate.
        relative_residual: f64,
    },
    /// The iteration converged but the result does not satisfy the equation to [`RESIDUAL_LIMIT`].
    #[error(
        "Riccati solution inaccurate after {iterations} iterations \
         (relative residual {relative_residual:.3e} > {RESIDUAL_LIMIT:e})"
    )]
    Inaccurate {
        /// Doubling steps done.
        iterations: usize,
        /// `‖lhs − rhs‖_F / ‖Σ‖_F`.
        relative_residual: f64,
    },
}

/// Solution of the scalar-measurement Riccati equation.
#[derive(Debug, Clone)]
pub struct DareSolution {
    /// `Σ∞`, the steady-state covariance of the one-step prediction error (`n × n`).
    pub sigma: Mat<f64>,
    /// `G = Σ∞ Cᵀ (C Σ∞ Cᵀ + Σ_w)⁻¹` (length `n`), the gain of Eq. "eq:G".
    pub gain: Vec<f64>,
    /// Doubling steps used: those of SDA plus those of the Newton correction, if one was made.
    pub iterations: usize,
    /// `‖Σ − (A Σ Aᵀ − A Σ Cᵀ S⁻¹ C Σ Aᵀ + Σ_v)‖_F / ‖Σ‖_F` with `S = C Σ Cᵀ + Σ_w`.
    pub relative_residual: f64,
}

/// Solution of the Riccati equation with a `p × n` measurement matrix.
#[derive(Debug, Clone)]
pub struct DareSolutionGeneral {
    /// `Σ∞` (`n × n`).
    pub sigma: Mat<f64>,
    /// `G = Σ∞ Cᵀ (C Σ∞ Cᵀ + Σ_w)⁻¹` (`n × p`).
    pub gain: Mat<f64>,
    /// Doubling steps used.
    pub iterations: usize,
    /// Relative residual, as in [`DareSolution::relative_residual`].
    pub relative_residual: f64,
}

/// Solves the Riccati equation of Sect. "sec:kalFilter" for one scalar measurement `y = c·x + w`.
///
/// `a` is `n × n`, `c` has length `n`, `sigma_v` (`Σ_v`, symmetric positive semi-definite) is
/// `n × n` and `sigma_w` is the measurement-noise variance `Σ_w > 0`.
pub fn solve_dare(
    a: MatRef<'_, f64>,
    c: &[f64],
    sigma_v: MatRef<'_, f64>,
    sigma_w: f64,
) -> Result<DareSolution, RiccatiError> {
    let c_row = Mat::from_fn(1, c.len(), |_, j| c[j]);
    let w = Mat::from_fn(1, 1, |_, _| sigma_w);
    if !sigma_w.is_finite() {
        return Err(RiccatiError::NonFinite { what: "sigma_w" });
    }
    if sigma_w <= 0.0 {
        return Err(RiccatiError::MeasurementNoiseNotPositive { value: sigma_w });
    }
    let s = solve_dare_general(a, c_row.as_ref(), sigma_v, w.as_ref())?;
    Ok(DareSolution {
        gain: (0..s.gain.nrows()).map(|i| s.gain[(i, 0)]).collect(),
        sigma: s.sigma,
        iterations: s.iterations,
        relative_residual: s.relative_residual,
    })
}

/// Solves the Riccati equation of Sect. "sec:kalFilter" for a `p × n` measurement matrix `c` and a
/// `p × p` symmetric positive definite measurement-noise covariance `sigma_w`.
pub fn solve_dare_general(
    a: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    sigma_v: MatRef<'_, f64>,
    sigma_w: MatRef<'_, f64>,
) -> Result<DareSolutionGeneral, RiccatiError> {
    let n = a.nrows();
    let p = c.nrows();
    if n == 0 || a.ncols() != n {
        return Err(RiccatiError::Shape {
            what: "A",
            expected: (n.max(1), n.max(1)),
            got: a.shape(),
        });
    }
    check_shape("C", c, (p.max(1), n))?;
    check_shape("Sigma_v", sigma_v, (n, n))?;
    check_shape("Sigma_w", sigma_w, (p, p))?;
    check_finite("A", a)?;
    check_finite("C", c)?;
    check_finite("Sigma_v", sigma_v)?;
    check_finite("Sigma_w", sigma_w)?;
    let q = symmetrised("Sigma_v", sigma_v)?;
    let r = symmetrised("Sigma_w", sigma_w)?;

    let min_eig = q
        .self_adjoint_eigenvalues(Side::Lower)
        .map_err(|_| RiccatiError::NonFinite { what: "Sigma_v" })?
        .into_iter()
        .fold(f64::INFINITY, f64::min);
    if min_eig < -SYMMETRY_TOLERANCE * q.norm_max() {
        return Err(RiccatiError::NotPositiveSemidefinite {
            what: "Sigma_v",
            min_eigenvalue: min_eig,
        });
    }
    let r_llt = r
        .llt(Side::Lower)
        .map_err(|_| RiccatiError::MeasurementNoiseNotPositive {
            value: if p == 1 { r[(0, 0)] } else { f64::NAN },
        })?;

    // G̃ = Cᵀ Σ_w⁻¹ C formed as Zᵀ Z with Z = L⁻¹ C, so that it is symmetric PSD to the bit.
    let l = r_llt.L();
    let mut z = c.to_owned();
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, z.as_mut(), Par::Seq);
    let mut g0 = Mat::zeros(n, n);
    gemm(g0.as_mut(), Accum::Replace, z.transpose(), z.as_ref(), 1.0);

    solve_prepared(a, c, q.as_ref(), r.as_ref(), g0)
}

/// The asymptotic Kalman gain of one baseline's AR model (DESIGN.md "Asymptotic Kalman gain").
///
/// `A = companion(v)` (Sect. "sec:eqState"), `C = e_1ᵀ`, `Σ_v = sigma_v2 · e_1 e_1ᵀ` (the AR
/// innovation variance, rad²) and `Σ_w = sigma_w2` (the measured phase variance, rad²). Works for
/// the random walk `v = (1, 0, …, 0)`, for the fitted models with `Σ v_i = 1` and for stationary
/// ones. `sigma_v2 = 0` with a model that has an eigenvalue on the unit circle has no stabilising
/// solution (nothing drives the mode, the filter would never correct it) and is reported as such.
///
/// Only `Σ[:, 0]` enters the gain; note that for `v = (1, 0, …, 0)` the gain is not `K e_1`: the
/// delayed states are the past phases, which each new measurement refines (a fixed-lag smoother),
/// `G_k = K (1 − K)^{k−1}` with `K` the scalar random-walk gain.
pub fn kalman_gain_ar(
    v: &[f64],
    sigma_v2: f64,
    sigma_w2: f64,
) -> Result<DareSolution, RiccatiError> {
    let n = v.len();
    if n == 0 {
        return Err(RiccatiError::Shape {
            what: "v",
            expected: (1, 1),
            got: (1, 0),
        });
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(RiccatiError::NonFinite { what: "v" });
    }
    if !sigma_v2.is_finite() {
        return Err(RiccatiError::NonFinite { what: "sigma_v2" });
    }
    if sigma_v2 < 0.0 {
        return Err(RiccatiError::NotPositiveSemidefinite {
            what: "sigma_v2",
            min_eigenvalue: sigma_v2,
        });
    }
    if !sigma_w2.is_finite() {
        return Err(RiccatiError::NonFinite { what: "sigma_w2" });
    }
    if sigma_w2 <= 0.0 {
        return Err(RiccatiError::MeasurementNoiseNotPositive { value: sigma_w2 });
    }
    // The inputs are valid by construction here, so the generic checks (an eigen-decomposition of
    // Σ_v among them) are skipped: this is the path run thousands of times per night.
    let a = super::ar::companion(v);
    let c = Mat::from_fn(1, n, |_, j| if j == 0 { 1.0 } else { 0.0 });
    let r = Mat::from_fn(1, 1, |_, _| sigma_w2);
    let q = Mat::from_fn(n, n, |i, j| if i == 0 && j == 0 { sigma_v2 } else { 0.0 });
    let g0 = Mat::from_fn(n, n, |i, j| {
        if i == 0 && j == 0 {
            1.0 / sigma_w2
        } else {
            0.0
        }
    });

    let s = solve_prepared(a.as_ref(), c.as_ref(), q.as_ref(), r.as_ref(), g0)?;
    Ok(DareSolution {
        gain: (0..n).map(|i| s.gain[(i, 0)]).collect(),
        sigma: s.sigma,
        iterations: s.iterations,
        relative_residual: s.relative_residual,
    })
}

/// SDA, then Newton refinement, then the residual check, on validated and symmetrised inputs;
/// `g0 = Cᵀ Σ_w⁻¹ C`.
fn solve_prepared(
    a: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
    g0: Mat<f64>,
) -> Result<DareSolutionGeneral, RiccatiError> {
    let fail_residual = |h: &Mat<f64>| evaluate(a, c, q, r, h).relative_residual;
    let (mut sigma, mut iterations) =
        sda(a, g0, q.to_owned()).map_err(|f| f.into_error(&fail_residual))?;
    let mut eval = evaluate(a, c, q, r, &sigma);
    for _ in 0..MAX_NEWTON_STEPS {
        if eval.relative_residual <= REFINE_ABOVE {
            break;
        }
        let Some((refined, steps)) = newton_step(a, c, &sigma, &eval) else {
            break;
        };
        let refined_eval = evaluate(a, c, q, r, &refined);
        iterations += steps;
        if refined_eval.relative_residual.is_nan()
            || refined_eval.relative_residual >= eval.relative_residual
        {
            break;
        }
        sigma = refined;
        eval = refined_eval;
    }
    if eval.relative_residual.is_nan() || eval.relative_residual > RESIDUAL_LIMIT {
        return Err(RiccatiError::Inaccurate {
            iterations,
            relative_residual: eval.relative_residual,
        });
    }
    Ok(DareSolutionGeneral {
        sigma,
        gain: eval.gain,
        iterations,
        relative_residual: eval.relative_residual,
    })
}

/// `dst = alpha · lhs · rhs` (`Replace`) or `dst += alpha · lhs · rhs` (`Add`), sequential: at
/// 30 × 30 threads cost more than they save, and the callers parallelise over baselines/windows.
fn gemm(
    dst: MatMut<'_, f64>,
    accum: Accum,
    lhs: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    alpha: f64,
) {
    matmul(dst, accum, lhs, rhs, alpha, Par::Seq);
}

/// Frobenius norm, scaled by the largest entry so that it neither overflows nor underflows.
/// (faer's `norm_l2` does the same with three accumulators and costs ≈ 9 µs at 30 × 30, several
/// matrix products' worth: it dominated the doubling step.)
fn frobenius(m: MatRef<'_, f64>) -> f64 {
    let scale = m.norm_max();
    if !(scale.is_finite() && scale > 0.0) {
        return scale;
    }
    let inv = 1.0 / scale;
    let mut acc = 0.0;
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            let x = m[(i, j)] * inv;
            acc += x * x;
        }
    }
    scale * acc.sqrt()
}

fn check_shape(
    what: &'static str,
    m: MatRef<'_, f64>,
    expected: (usize, usize),
) -> Result<(), RiccatiError> {
    if m.shape() == expected {
        Ok(())
    } else {
        Err(RiccatiError::Shape {
            what,
            expected,
            got: m.shape(),
        })
    }
}

fn check_finite(what: &'static str, m: MatRef<'_, f64>) -> Result<(), RiccatiError> {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if !m[(i, j)].is_finite() {
                return Err(RiccatiError::NonFinite { what });
            }
        }
    }
    Ok(())
}

fn symmetrised(what: &'static str, m: MatRef<'_, f64>) -> Result<Mat<f64>, RiccatiError> {
    let scale = m.norm_max();
    let mut asym = 0.0_f64;
    for j in 0..m.ncols() {
        for i in 0..j {
            asym = asym.max((m[(i, j)] - m[(j, i)]).abs());
        }
    }
    if asym > SYMMETRY_TOLERANCE * scale {
        return Err(RiccatiError::NotSymmetric {
            what,
            asymmetry: asym / scale,
        });
    }
    Ok(Mat::from_fn(m.nrows(), m.ncols(), |i, j| {
        0.5 * (m[(i, j)] + m[(j, i)])
    }))
}

/// How the doubling failed, with the last finite `H_k` to report a residual from.
struct SdaFailure {
    reason: Option<&'static str>,
    iterations: usize,
    last_h: Mat<f64>,
}

impl SdaFailure {
    fn into_error(self, residual: &dyn Fn(&Mat<f64>) -> f64) -> RiccatiError {
        let relative_residual = residual(&self.last_h);
        match self.reason {
            Some(reason) => RiccatiError::NoStabilisingSolution {
                reason,
                iterations: self.iterations,
                relative_residual,
            },
            None => RiccatiError::NotConverged {
                iterations: self.iterations,
                relative_residual,
            },
        }
    }
}

/// SDA-1 on the dual equation: `A_0 = Aᵀ`, `G_0 = Cᵀ Σ_w⁻¹ C`, `H_0 = Σ_v`,
///
/// `W = I + G_k H_k`, `A_{k+1} = A_k W⁻¹ A_k`, `G_{k+1} = G_k + A_k W⁻¹ G_k A_kᵀ`,
/// `H_{k+1} = H_k + A_kᵀ H_k W⁻¹ A_k`;
///
/// `H_k` increases monotonically to `Σ∞`. `W` is never singular: `G_k H_k` has a non-negative
/// spectrum for positive semi-definite `G_k`, `H_k`.
fn sda(a: MatRef<'_, f64>, g0: Mat<f64>, h0: Mat<f64>) -> Result<(Mat<f64>, usize), SdaFailure> {
    let n = a.nrows();
    let a_scale = frobenius(a).max(1.0);
    let mut ak = a.transpose().to_owned();
    let mut a_next = Mat::<f64>::zeros(n, n);
    let mut gk = g0;
    let mut hk = h0;
    let mut w = Mat::<f64>::zeros(n, n);
    let mut w_inv_a = Mat::<f64>::zeros(n, n);
    let mut w_inv_g = Mat::<f64>::zeros(n, n);
    let mut t = Mat::<f64>::zeros(n, n);
    let mut dh = Mat::<f64>::zeros(n, n);
    let identity = Mat::<f64>::identity(n, n);
    let mut h_settled = false;

    for k in 1..=MAX_ITERATIONS {
        w.copy_from(&identity);
        gemm(w.as_mut(), Accum::Add, gk.as_ref(), hk.as_ref(), 1.0);
        let lu = w.partial_piv_lu();
        w_inv_a.copy_from(&ak);
        lu.solve_in_place(w_inv_a.as_mut());
        w_inv_g.copy_from(&gk);
        lu.solve_in_place(w_inv_g.as_mut());

        gemm(
            a_next.as_mut(),
            Accum::Replace,
            ak.as_ref(),
            w_inv_a.as_ref(),
            1.0,
        );
        gemm(
            t.as_mut(),
            Accum::Replace,
            ak.as_ref(),
            w_inv_g.as_ref(),
            1.0,
        );
        gemm(gk.as_mut(), Accum::Add, t.as_ref(), ak.transpose(), 1.0);
        gemm(
            t.as_mut(),
            Accum::Replace,
            hk.as_ref(),
            w_inv_a.as_ref(),
            1.0,
        );
        gemm(dh.as_mut(), Accum::Replace, ak.transpose(), t.as_ref(), 1.0);

        let last_h = hk.clone();
        // The exact iterates are symmetric; rounding is not, and an asymmetric H_k would drift.
        for j in 0..n {
            for i in 0..=j {
                let h = 0.5 * (dh[(i, j)] + dh[(j, i)]);
                hk[(i, j)] += h;
                let g = 0.5 * (gk[(i, j)] + gk[(j, i)]);
                gk[(i, j)] = g;
                if i != j {
                    hk[(j, i)] = hk[(i, j)];
                    gk[(j, i)] = g;
                }
            }
        }
        std::mem::swap(&mut ak, &mut a_next);

        let finite = |m: &Mat<f64>| m.norm_max().is_finite();
        if !(finite(&hk) && finite(&gk) && finite(&ak)) {
            return Err(SdaFailure {
                reason: Some("doubling iterates diverged"),
                iterations: k,
                last_h,
            });
        }
        let h_norm = frobenius(hk.as_ref());
        let step = frobenius(dh.as_ref());
        h_settled = step <= STEP_TOLERANCE * h_norm;
        if h_settled && frobenius(ak.as_ref()) <= VANISH_TOLERANCE * a_scale {
            return Ok((hk, k));
        }
    }
    Err(SdaFailure {
        reason: h_settled.then_some("closed loop does not decay: a mode on or outside the unit circle is undriven or unobservable"),
        iterations: MAX_ITERATIONS,
        last_h: hk,
    })
}

/// The equation evaluated at one `Σ`.
struct Evaluation {
    /// `rhs(Σ) − Σ`, `rhs(Σ) = A (Σ − G C Σ) Aᵀ + Σ_v`.
    residual: Mat<f64>,
    /// `‖rhs(Σ) − Σ‖_F / ‖Σ‖_F`.
    relative_residual: f64,
    /// `G = Σ Cᵀ S⁻¹`, `S = C Σ Cᵀ + Σ_w` (`n × p`).
    gain: Mat<f64>,
}

fn evaluate(
    a: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
    sigma: &Mat<f64>,
) -> Evaluation {
    let c_sigma = c * sigma.as_ref();
    let mut s = r.to_owned();
    gemm(s.as_mut(), Accum::Add, c_sigma.as_ref(), c.transpose(), 1.0);
    // Gᵀ = S⁻¹ C Σ (Σ and S symmetric).
    let mut gain_t = c_sigma.clone();
    s.partial_piv_lu().solve_in_place(gain_t.as_mut());
    let gain = gain_t.transpose().to_owned();
    let mut filtered = sigma.clone();
    gemm(
        filtered.as_mut(),
        Accum::Add,
        gain.as_ref(),
        c_sigma.as_ref(),
        -1.0,
    );
    let mut rhs = q.to_owned();
    let af = a * filtered.as_ref();
    gemm(rhs.as_mut(), Accum::Add, af.as_ref(), a.transpose(), 1.0);
    let residual = &rhs - sigma;
    let denom = frobenius(sigma.as_ref())
        .max(frobenius(q))
        .max(f64::MIN_POSITIVE);
    let relative_residual = frobenius(residual.as_ref()) / denom;
    Evaluation {
        residual,
        relative_residual,
        gain,
    }
}

/// One Newton step `Σ + Δ`, `Δ − F Δ Fᵀ = rhs(Σ) − Σ`, `F = A (I − G C)` the closed loop: the
/// Fréchet derivative of `rhs` at `Σ` is `Δ ↦ F Δ Fᵀ`.
///
/// SDA loses digits when the closed loop is nearly marginal (a sharp vibration line the filter
/// barely damps: ρ(F) = 1 − 1e-4 leaves residuals ≈ 1e-10..1e-9); the correction is small, so a few
/// digits of `Δ` restore the residual to rounding level. The Stein equation is solved by doubling,
/// `Δ ← Δ + F_j Δ F_jᵀ`, `F_{j+1} = F_j²`. Returns `None` if that does not settle.
fn newton_step(
    a: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    sigma: &Mat<f64>,
    eval: &Evaluation,
) -> Option<(Mat<f64>, usize)> {
    let n = a.nrows();
    let gc = &eval.gain * c;
    let mut f = a.to_owned();
    let agc = a * gc.as_ref();
    f -= &agc;
    let mut delta = eval.residual.clone();
    let mut t = Mat::<f64>::zeros(n, n);
    let mut inc = Mat::<f64>::zeros(n, n);
    let mut f_next = Mat::<f64>::zeros(n, n);
    for j in 1..=MAX_ITERATIONS {
        gemm(t.as_mut(), Accum::Replace, f.as_ref(), delta.as_ref(), 1.0);
        gemm(inc.as_mut(), Accum::Replace, t.as_ref(), f.transpose(), 1.0);
        delta += &inc;
        gemm(f_next.as_mut(), Accum::Replace, f.as_ref(), f.as_ref(), 1.0);
        std::mem::swap(&mut f, &mut f_next);
        if !delta.norm_max().is_finite() || !f.norm_max().is_finite() {
            return None;
        }
        if frobenius(inc.as_ref()) <= STEP_TOLERANCE * frobenius(delta.as_ref()) {
            let refined = Mat::from_fn(n, n, |i, k| {
                sigma[(i, k)] + 0.5 * (delta[(i, k)] + delta[(k, i)])
            });
            return Some((refined, j));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::super::ar::{companion, random_walk, v_from_p};
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// AR coefficients of a stationary model from reflection coefficients (Levinson step-up):
    /// every |k_i| < 1 guarantees all roots inside the unit circle.
    fn stationary_ar(reflection: &[f64]) -> Vec<f64> {
        let mut a: Vec<f64> = Vec::new();
        for &k in reflection {
            let prev = a.clone();
            let m = prev.len();
            a.push(k);
            for i in 0..m {
                a[i] = prev[i] - k * prev[m - 1 - i];
            }
        }
        a
    }

    fn random_stationary(rng: &mut ChaCha8Rng, order: usize, kmax: f64) -> Vec<f64> {
        let k: Vec<f64> = (0..order).map(|_| rng.random_range(-kmax..kmax)).collect();
        stationary_ar(&k)
    }

    fn e1e1(n: usize, s: f64) -> Mat<f64> {
        Mat::from_fn(n, n, |i, j| if i == 0 && j == 0 { s } else { 0.0 })
    }

    /// The Kalman covariance recursion (Riccati difference equation), iterated to a fixed point.
    fn brute_force(
        a: &Mat<f64>,
        c: &Mat<f64>,
        q: &Mat<f64>,
        r: &Mat<f64>,
        s0: Mat<f64>,
    ) -> Mat<f64> {
        let mut s = s0;
        for it in 0..2_000_000 {
            let cs = c * &s;
            let sm = &cs * c.transpose() + r;
            let gt = sm.partial_piv_lu().solve(&cs);
            let filt = &s - gt.transpose() * &cs;
            let next = a * &filt * a.transpose() + q;
            let next = Mat::from_fn(next.nrows(), next.ncols(), |i, j| {
                0.5 * (next[(i, j)] + next[(j, i)])
            });
            let step = (&next - &s).norm_l2();
            s = next;
            if step <= 1e-15 * s.norm_l2() {
                eprintln!("brute force converged in {it} steps");
                return s;
            }
        }
        panic!("brute-force recursion did not converge");
    }

    fn rel(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
        (a - b).norm_l2() / b.norm_l2()
    }

    #[test]
    fn scalar_random_walk_closed_form() {
        for &(qv, rw) in &[
            (1.0, 1.0),
            (0.01, 1.0),
            (1e-6, 1.0),
            (1.0, 1e-4),
            (3.0, 0.2),
            (1e-8, 2.0),
        ] {
            let a = Mat::from_fn(1, 1, |_, _| 1.0);
            let q = Mat::from_fn(1, 1, |_, _| qv);
            let sol = solve_dare(a.as_ref(), &[1.0], q.as_ref(), rw).unwrap();
            let sigma = 0.5 * (qv + (qv * qv + 4.0 * qv * rw).sqrt());
            let k = sigma / (sigma + rw);
            eprintln!(
                "q={qv:e} r={rw:e}: it={} res={:.2e} Σ={} K={}",
                sol.iterations,
                sol.relative_residual,
                sol.sigma[(0, 0)],
                sol.gain[0]
            );
            assert!((sol.sigma[(0, 0)] - sigma).abs() <= 1e-12 * sigma);
            assert!((sol.gain[0] - k).abs() <= 1e-12 * k);
            assert!(sol.relative_residual <= 1e-12);
            // Same through the AR entry point.
            let ar = kalman_gain_ar(&[1.0], qv, rw).unwrap();
            assert!((ar.gain[0] - k).abs() <= 1e-12 * k);
        }
    }

    #[test]
    fn random_walk_order_30_is_a_fixed_lag_smoother() {
        for &(qv, rw) in &[(1.0, 1.0), (0.05, 1.0), (1e-4, 1.0), (1.0, 0.01)] {
            let sol = kalman_gain_ar(&random_walk(30), qv, rw).unwrap();
            let sigma = 0.5 * (qv + (qv * qv + 4.0 * qv * rw).sqrt());
            let k = sigma / (sigma + rw);
            eprintln!(
                "RW30 q={qv:e} r={rw:e}: it={} res={:.2e} G[0..4]={:?}",
                sol.iterations,
                sol.relative_residual,
                &sol.gain[..4]
            );
            assert!(sol.relative_residual <= 1e-12);
            assert!((sol.sigma[(0, 0)] - sigma).abs() <= 1e-12 * sigma);
            assert!((sol.gain[0] - k).abs() <= 1e-12 * k);
            // Each delayed state is a past phase; the innovation refines it with weight
            // K (1 − K)^{lag}: the first component alone is not the whole answer.
            for (lag, &g) in sol.gain.iter().enumerate() {
                let expect = k * (1.0 - k).powi(lag as i32);
                assert!(
                    (g - expect).abs() <= 1e-12 * k,
                    "lag {lag}: {g} vs {expect}"
                );
            }
        }
    }

    #[test]
    fn residual_below_1e_9_for_ar30_models() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut worst = 0.0_f64;
        for trial in 0..40 {
            let kmax = [0.3, 0.7, 0.95][trial % 3];
            let p = random_stationary(&mut rng, 29, kmax);
            // Alternate integrated (Σ v = 1) and stationary models.
            let v = if trial % 2 == 0 {
                v_from_p(&p)
            } else {
                random_stationary(&mut rng, 30, kmax)
            };
            let qv = 10f64.powf(rng.random_range(-4.0..1.0));
            let rw = 10f64.powf(rng.random_range(-2.0..1.0));
            let sol = kalman_gain_ar(&v, qv, rw).unwrap();
            worst = worst.max(sol.relative_residual);
            assert!(
                sol.relative_residual <= 1e-9,
                "trial {trial}: {:e}",
                sol.relative_residual
            );
            assert!(sol.gain.iter().all(|g| g.is_finite()));
        }
        eprintln!("worst AR(30) relative residual {worst:.2e}");
        // Without the Newton correction the resonant (k = 0.95) models leave ≈ 1e-10.
        assert!(worst <= 1e-12);
    }

    #[test]
    fn matches_brute_force_recursion() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 30;
        let c = Mat::from_fn(1, n, |_, j| if j == 0 { 1.0 } else { 0.0 });
        let r = Mat::from_fn(1, 1, |_, _| 0.5);
        let cases = [
            v_from_p(&random_stationary(&mut rng, 29, 0.5)),
            random_stationary(&mut rng, 30, 0.6),
            random_walk(30),
        ];
        for (i, v) in cases.iter().enumerate() {
            let a = companion(v);
            let q = e1e1(n, 1.0);
            let sol = kalman_gain_ar(v, 1.0, 0.5).unwrap();
            let from_q = brute_force(&a, &c, &q, &r, q.clone());
            let from_i = brute_force(&a, &c, &q, &r, Mat::identity(n, n));
            let (e_q, e_i) = (rel(&sol.sigma, &from_q), rel(&sol.sigma, &from_i));
            eprintln!(
                "case {i}: it={} res={:.2e} vs brute force {e_q:.2e} / {e_i:.2e}",
                sol.iterations, sol.relative_residual
            );
            assert!(e_q <= 1e-8 && e_i <= 1e-8);
        }
        // General C (p = 2) and a full Σ_v through the generic entry point.
        let a = Mat::from_fn(3, 3, |i, j| {
            [[0.9, 0.2, 0.0], [-0.1, 0.8, 0.3], [0.0, 0.1, 1.02]][i][j]
        });
        let c = Mat::from_fn(2, 3, |i, j| [[1.0, 0.0, 0.5], [0.0, 1.0, 0.0]][i][j]);
        let q = Mat::from_fn(3, 3, |i, j| {
            [[1.0, 0.2, 0.0], [0.2, 0.5, 0.1], [0.0, 0.1, 0.3]][i][j]
        });
        let r = Mat::from_fn(2, 2, |i, j| [[0.4, 0.1], [0.1, 0.2]][i][j]);
        let sol = solve_dare_general(a.as_ref(), c.as_ref(), q.as_ref(), r.as_ref()).unwrap();
        let bf = brute_force(&a, &c, &q, &r, q.clone());
        eprintln!(
            "general: it={} res={:.2e} vs brute force {:.2e}",
            sol.iterations,
            sol.relative_residual,
            rel(&sol.sigma, &bf)
        );
        assert!(rel(&sol.sigma, &bf) <= 1e-8);
        assert!(sol.relative_residual <= 1e-12);
        assert_eq!(sol.gain.shape(), (3, 2));
    }

    #[test]
    fn errors_are_typed() {
        let a = Mat::from_fn(2, 2, |i, j| if i == j { [1.2, 0.5][i] } else { 0.0 });
        // The unstable mode (1.2) is invisible to C = (0, 1) and driven by Σ_v: Σ_11 grows
        // without bound.
        let q = Mat::<f64>::identity(2, 2);
        let e = solve_dare(a.as_ref(), &[0.0, 1.0], q.as_ref(), 1.0).unwrap_err();
        eprintln!("{e}");
        assert!(
            matches!(e, RiccatiError::NoStabilisingSolution { iterations, .. } if iterations < MAX_ITERATIONS)
        );
        // The same mode undriven: Σ_11 = 0 solves the equation, but the closed loop keeps 1.2.
        let q = Mat::from_fn(2, 2, |i, j| if i == 1 && j == 1 { 1.0 } else { 0.0 });
        let e = solve_dare(a.as_ref(), &[0.0, 1.0], q.as_ref(), 1.0).unwrap_err();
        eprintln!("{e}");
        assert!(matches!(e, RiccatiError::NoStabilisingSolution { .. }));
        // A random walk with no process noise: the marginal mode is never corrected.
        let e = kalman_gain_ar(&random_walk(30), 0.0, 1.0).unwrap_err();
        eprintln!("{e}");
        assert!(
            matches!(e, RiccatiError::NoStabilisingSolution { iterations: MAX_ITERATIONS, relative_residual, .. } if relative_residual == 0.0)
        );
        // ... whereas for a stable model Σ = 0 is the stabilising solution.
        assert_eq!(
            kalman_gain_ar(&[0.5, 0.2], 0.0, 1.0).unwrap().gain,
            vec![0.0, 0.0]
        );

        let q = Mat::<f64>::identity(2, 2);
        assert_eq!(
            solve_dare(a.as_ref(), &[1.0, 1.0], q.as_ref(), 0.0).unwrap_err(),
            RiccatiError::MeasurementNoiseNotPositive { value: 0.0 }
        );
        assert_eq!(
            solve_dare(a.as_ref(), &[1.0, f64::NAN], q.as_ref(), 1.0).unwrap_err(),
            RiccatiError::NonFinite { what: "C" }
        );
        assert_eq!(
            kalman_gain_ar(&[1.0, f64::NAN], 1.0, 1.0).unwrap_err(),
            RiccatiError::NonFinite { what: "v" }
        );
        assert_eq!(
            kalman_gain_ar(&[1.0], 1.0, f64::INFINITY).unwrap_err(),
            RiccatiError::NonFinite { what: "sigma_w2" }
        );
        assert!(matches!(
            solve_dare(a.as_ref(), &[1.0, 0.0, 0.0], q.as_ref(), 1.0).unwrap_err(),
            RiccatiError::Shape {
                what: "C",
                expected: (1, 2),
                got: (1, 3)
            }
        ));
        let q_bad = Mat::from_fn(2, 2, |i, j| if i == j { [1.0, -0.1][i] } else { 0.0 });
        assert!(matches!(
            solve_dare(a.as_ref(), &[1.0, 1.0], q_bad.as_ref(), 1.0).unwrap_err(),
            RiccatiError::NotPositiveSemidefinite {
                what: "Sigma_v",
                ..
            }
        ));
        let q_asym = Mat::from_fn(2, 2, |i, j| {
            if i == 0 && j == 1 {
                0.3
            } else if i == j {
                1.0
            } else {
                0.0
            }
        });
        assert!(matches!(
            solve_dare(a.as_ref(), &[1.0, 1.0], q_asym.as_ref(), 1.0).unwrap_err(),
            RiccatiError::NotSymmetric {
                what: "Sigma_v",
                ..
            }
        ));
    }

    /// Speed of the hot path; run with
    /// `cargo test --release --lib ident::riccati::tests::timing -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn timing() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let models: Vec<(Vec<f64>, f64)> = (0..4300)
            .map(|i| {
                let v = if i % 10 == 0 {
                    random_walk(30)
                } else {
                    v_from_p(&random_stationary(&mut rng, 29, 0.9))
                };
                (v, 10f64.powf(rng.random_range(-3.0..0.0)))
            })
            .collect();
        let t0 = std::time::Instant::now();
        let mut iters = 0;
        let mut worst = 0.0_f64;
        for (v, qv) in &models {
            let s = kalman_gain_ar(v, *qv, 0.3).unwrap();
            iters += s.iterations;
            worst = worst.max(s.relative_residual);
        }
        let dt = t0.elapsed().as_secs_f64();
        eprintln!(
            "{} solves in {dt:.3} s: {:.1} µs per solve, {:.1} iterations on average, worst residual {worst:.2e}",
            models.len(),
            1e6 * dt / models.len() as f64,
            iters as f64 / models.len() as f64
        );
    }
}
