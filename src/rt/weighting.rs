//! Weighting and projections of Sect. "sec:I" (Eqs. "eq:sinvPD", "eq:sinvPD2").
//!
//! `W = diag(w_ij)`, `w = 0` where `1/⟨Var Φ⟩_40 < snr_gd²`, else `1/Var Φ`. The SVD of the
//! symmetric positive semi-definite `MᵀWM` is its eigendecomposition (`U = V`). The rank is
//! **not** found by testing singular values against zero: it is `4 − (number of connected
//! components of the graph of telescopes whose edges are the baselines with w > 0)` — a lost
//! telescope leaves `s ≈ 1e−15` and, inverted, gains of `1e15` (DESIGN.md §4 item 6).
//!
//! - `S†GD` inverts the `rank` largest singular values;
//! - `S†PD` (Eq. "eq:sinvPD"): `1/s` if `s > snr_pd²`, else `s/snr_pd⁴`, on the same `rank` values;
//! - `I⁶ = M V S† Uᵀ Mᵀ W` (Eq. "eq:sinvPD2"), idempotent for GD with trace = rank;
//! - `I_GD⁴ = M† I_GD⁶ M` (the paper's `M I⁶ M†` has mismatched dimensions).

use crate::geometry::{BASELINES, N_BASE, N_TEL};
use nalgebra::{Matrix4, Matrix6, SymmetricEigen};

/// Projections for one DIT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projections {
    /// Rank of `I_GD⁶`: 4 − connected components.
    pub rank: usize,
    /// Singular values of `MᵀWM`, descending.
    pub singular_values: [f64; N_TEL],
    /// `I_GD⁶` (6×6).
    pub i_gd6: Matrix6<f64>,
    /// `I_PD⁶` (6×6).
    pub i_pd6: Matrix6<f64>,
    /// `I_GD⁴ = M† I_GD⁶ M` (4×4).
    pub i_gd4: Matrix4<f64>,
}

/// Rank of the tracked-baseline graph: 4 − number of connected components (isolated telescopes
/// count as components).
pub fn rank_from_weights(w: &[f64; N_BASE]) -> usize {
    // Union-find on four nodes.
    let mut parent = [0usize, 1, 2, 3];
    fn find(p: &mut [usize; 4], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    let mut components = N_TEL;
    for (b, &(i, j)) in BASELINES.iter().enumerate() {
        if w[b] > 0.0 {
            let (ri, rj) = (find(&mut parent, i), find(&mut parent, j));
            if ri != rj {
                parent[ri] = rj;
                components -= 1;
            }
        }
    }
    N_TEL - components
}

/// `MᵀWM`, the weighted Laplacian of the telescope graph.
pub fn mtwm(w: &[f64; N_BASE]) -> Matrix4<f64> {
    let mut l = Matrix4::zeros();
    for (b, &(i, j)) in BASELINES.iter().enumerate() {
        let wb = w[b];
        l[(i, i)] += wb;
        l[(j, j)] += wb;
        l[(i, j)] -= wb;
        l[(j, i)] -= wb;
    }
    l
}

/// All projections of one DIT from the weights (Eqs. "eq:sinvPD", "eq:sinvPD2").
pub fn projections(w: &[f64; N_BASE], snr_pd: f64) -> Projections {
    let rank = rank_from_weights(w);
    let l = mtwm(w);
    let eig = SymmetricEigen::new(l);
    // Sort eigenpairs by decreasing eigenvalue (nalgebra does not order them).
    let mut order = [0usize, 1, 2, 3];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut s = [0.0; N_TEL];
    let mut sinv_gd = [0.0; N_TEL];
    let mut sinv_pd = [0.0; N_TEL];
    let thr = snr_pd * snr_pd;
    for (k, &o) in order.iter().enumerate() {
        s[k] = eig.eigenvalues[o].max(0.0);
        if k < rank && s[k] > 0.0 {
            sinv_gd[k] = 1.0 / s[k];
            sinv_pd[k] = if s[k] > thr {
                1.0 / s[k]
            } else {
                s[k] / (thr * thr)
            };
        }
    }
    // (MᵀWM)† = V S† Vᵀ; then I⁶ = M (MᵀWM)† Mᵀ W.
    let mut pinv_gd = Matrix4::zeros();
    let mut pinv_pd = Matrix4::zeros();
    for (k, &o) in order.iter().enumerate().take(rank) {
        let v = eig.eigenvectors.column(o);
        let vvt = v * v.transpose();
        pinv_gd += vvt * sinv_gd[k];
        pinv_pd += vvt * sinv_pd[k];
    }
    let i_gd6 = i6(&pinv_gd, w);
    let i_pd6 = i6(&pinv_pd, w);
    let i_gd4 = i4(&i_gd6);
    Projections {
        rank,
        singular_values: s,
        i_gd6,
        i_pd6,
        i_gd4,
    }
}

/// `M P Mᵀ W` for a 4×4 `P`, without forming `M`.
fn i6(p: &Matrix4<f64>, w: &[f64; N_BASE]) -> Matrix6<f64> {
    let mut out = Matrix6::zeros();
    for (a, &(i, j)) in BASELINES.iter().enumerate() {
        for (b, &(k, l)) in BASELINES.iter().enumerate() {
            // (M P Mᵀ)_ab = P_jl − P_jk − P_il + P_ik for a = (i,j), b = (k,l).
            let mpm = p[(j, l)] - p[(j, k)] - p[(i, l)] + p[(i, k)];
            out[(a, b)] = mpm * w[b];
        }
    }
    out
}

/// `I⁴ = M† I⁶ M`.
fn i4(i6: &Matrix6<f64>) -> Matrix4<f64> {
    let m = crate::geometry::m_matrix();
    crate::geometry::m_dagger() * i6 * m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_idempotent(p: &Projections) {
        let sq = p.i_gd6 * p.i_gd6;
        assert!((sq - p.i_gd6).abs().max() < 1e-9, "I_GD⁶ not idempotent");
        assert!(
            (p.i_gd6.trace() - p.rank as f64).abs() < 1e-9,
            "trace {} rank {}",
            p.i_gd6.trace(),
            p.rank
        );
    }

    #[test]
    fn ranks_as_baselines_switch_off() {
        let w_all = [4.0, 9.0, 2.5, 16.0, 5.0, 7.0];
        let p = projections(&w_all, 1.5);
        assert_eq!(p.rank, 3);
        check_idempotent(&p);
        // Telescope 2 lost: baselines 12, 23, 24 off.
        let w = [0.0, 9.0, 2.5, 0.0, 0.0, 7.0];
        let p = projections(&w, 1.5);
        assert_eq!(p.rank, 2);
        check_idempotent(&p);
        // Only 12 and 34: two unconnected pairs.
        let w = [4.0, 0.0, 0.0, 0.0, 0.0, 7.0];
        let p = projections(&w, 1.5);
        assert_eq!(p.rank, 2);
        check_idempotent(&p);
        // Only 12.
        let w = [4.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let p = projections(&w, 1.5);
        assert_eq!(p.rank, 1);
        check_idempotent(&p);
        // None.
        let p = projections(&[0.0; 6], 1.5);
        assert_eq!(p.rank, 0);
        assert_eq!(p.i_gd6, Matrix6::zeros());
        assert_eq!(p.i_gd4, Matrix4::zeros());
    }

    #[test]
    fn no_gain_beyond_smallest_kept_singular_value() {
        // One baseline with a tiny weight: the rank is 3 and its singular value is tiny; the
        // pseudo-inverse may be large but bounded by 1/s_min, never 1e15 from a null direction.
        let w = [1e-6, 0.0, 0.0, 5.0, 5.0, 5.0];
        let p = projections(&w, 1.5);
        assert_eq!(p.rank, 3);
        let s_min = p.singular_values[p.rank - 1];
        let pinv_norm = {
            let l = mtwm(&w);
            let eig = SymmetricEigen::new(l);
            let mut m: f64 = 0.0;
            for k in 0..4 {
                if eig.eigenvalues[k] > 1e-12 {
                    m = m.max(1.0 / eig.eigenvalues[k]);
                }
            }
            m
        };
        assert!(pinv_norm <= 1.0 / s_min * (1.0 + 1e-9));
        // A lost telescope's null direction is never inverted.
        let w = [0.0, 9.0, 2.5, 0.0, 0.0, 7.0];
        let p = projections(&w, 1.5);
        assert!(p.i_gd6.abs().max() < 10.0, "{}", p.i_gd6);
    }

    #[test]
    fn full_rank_projects_onto_piston_space() {
        let w = [1.0; 6];
        let p = projections(&w, 1.5);
        // With equal weights I⁶ is the orthogonal projector onto range(M): closures vanish.
        let closure = nalgebra::Vector6::new(1.0, -1.0, 0.0, 1.0, 0.0, 0.0); // Θ_123 direction
        let out = p.i_gd6 * closure;
        assert!(out.norm() < 1e-12);
        // I_GD⁴ = I − 11ᵀ/4.
        assert!((p.i_gd4 - crate::geometry::piston_projector()).abs().max() < 1e-12);
    }

    #[test]
    fn pd_weights_down_low_snr_eigenvalues() {
        // Weights 1/Var = S/N² = 1: singular values below snr_pd² = 2.25 are weighted s/snr⁴.
        let w = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let p = projections(&w, 1.5);
        assert_eq!(p.rank, 1);
        // s = 2 (Laplacian of one edge of weight 1); I_PD⁶ = I_GD⁶ · (s/snr⁴)/(1/s) = s²/snr⁴.
        let ratio = p.i_pd6[(0, 0)] / p.i_gd6[(0, 0)];
        assert!((ratio - 4.0 / 1.5f64.powi(4)).abs() < 1e-12, "{ratio}");
    }
}
