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
    /// Per telescope, the label (root telescope) of its connected component of the
    /// tracked-baseline graph ([`components`]).
    pub component: [usize; N_TEL],
    /// `I_GD⁶` (6×6).
    pub i_gd6: Matrix6<f64>,
    /// `I_PD⁶` (6×6).
    pub i_pd6: Matrix6<f64>,
    /// `I_GD⁴ = M† I_GD⁶ M` (4×4).
    pub i_gd4: Matrix4<f64>,
}

/// Connected components of the tracked-baseline graph: a label per telescope (the root of its
/// component) and the number of components (isolated telescopes count).
pub fn components(w: &[f64; N_BASE]) -> ([usize; N_TEL], usize) {
    let mut parent = [0usize, 1, 2, 3];
    fn find(p: &mut [usize; 4], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    let mut count = N_TEL;
    for (b, &(i, j)) in BASELINES.iter().enumerate() {
        if w[b] > 0.0 {
            let (ri, rj) = (find(&mut parent, i), find(&mut parent, j));
            if ri != rj {
                parent[ri] = rj;
                count -= 1;
            }
        }
    }
    let mut label = [0usize; N_TEL];
    for (t, l) in label.iter_mut().enumerate() {
        *l = find(&mut parent, t);
    }
    (label, count)
}

/// Rank of the tracked-baseline graph: 4 − number of connected components.
pub fn rank_from_weights(w: &[f64; N_BASE]) -> usize {
    N_TEL - components(w).1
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

/// Singular values of `MᵀWM`, descending (its eigenvalues: the matrix is symmetric PSD).
pub fn singular_values(w: &[f64; N_BASE]) -> [f64; N_TEL] {
    let eig = SymmetricEigen::new(mtwm(w));
    let mut s: [f64; N_TEL] = std::array::from_fn(|k| eig.eigenvalues[k].max(0.0));
    s.sort_by(|a, b| b.total_cmp(a));
    s
}

/// All projections of one DIT from the weights (Eqs. "eq:sinvPD", "eq:sinvPD2").
///
/// The `rank` largest singular values of the Laplacian `L = MᵀWM` are exactly those outside its
/// null space, which is spanned by the indicator vectors of the connected components. So
/// `(MᵀWM)^†GD = (L + P₀)⁻¹ − P₀`, with `P₀` the projector on that null space — a 4×4 inverse
/// instead of an SVD, and no singular value is compared with zero. The SVD is needed only for
/// `S†PD` when a kept singular value may be below `snr_pd²`; since `L^†` is PSD its largest
/// eigenvalue is at most its trace, so `trace(L^†) < 1/snr_pd²` proves that none is, and then
/// `I_PD⁶ = I_GD⁶`.
pub fn projections(w: &[f64; N_BASE], snr_pd: f64) -> Projections {
    let (label, ncomp) = components(w);
    let rank = N_TEL - ncomp;
    if rank == 0 {
        return Projections {
            rank,
            component: label,
            i_gd6: Matrix6::zeros(),
            i_pd6: Matrix6::zeros(),
            i_gd4: Matrix4::zeros(),
        };
    }
    let l = mtwm(w);
    let mut p0 = Matrix4::zeros();
    for a in 0..N_TEL {
        let size = label.iter().filter(|&&x| x == label[a]).count() as f64;
        for b in 0..N_TEL {
            if label[a] == label[b] {
                p0[(a, b)] = 1.0 / size;
            }
        }
    }
    // L + P₀ is positive definite (every tracked weight is ≥ 1/(40·…) through the snr_gd
    // threshold); should rounding ever defeat the inverse, the SVD path gives the same matrix.
    let pinv_gd = match (l + p0).try_inverse() {
        Some(inv) => inv - p0,
        None => pinv_pd_from_svd(&l, rank, 0.0),
    };
    let thr = snr_pd * snr_pd;
    let pinv_pd = if pinv_gd.trace() < 1.0 / thr {
        pinv_gd
    } else {
        pinv_pd_from_svd(&l, rank, thr)
    };
    let i_gd6 = i6(&pinv_gd, w);
    let i_pd6 = i6(&pinv_pd, w);
    // I⁴ = M† M L† L = (I − 11ᵀ/4)(I − P₀).
    let i_gd4 = crate::geometry::piston_projector() * (Matrix4::identity() - p0);
    Projections {
        rank,
        component: label,
        i_gd6,
        i_pd6,
        i_gd4,
    }
}

/// `V S†PD Vᵀ` of Eq. "eq:sinvPD": `1/s` above `snr_pd²`, `s/snr_pd⁴` below, on the `rank`
/// largest singular values.
fn pinv_pd_from_svd(l: &Matrix4<f64>, rank: usize, thr: f64) -> Matrix4<f64> {
    let eig = SymmetricEigen::new(*l);
    let mut order = [0usize, 1, 2, 3];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut pinv = Matrix4::zeros();
    for &o in order.iter().take(rank) {
        let s = eig.eigenvalues[o].max(0.0);
        if s > 0.0 {
            let v = eig.eigenvectors.column(o);
            let sinv = if s > thr { 1.0 / s } else { s / (thr * thr) };
            pinv += v * v.transpose() * sinv;
        }
    }
    pinv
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
        let s_min = singular_values(&w)[p.rank - 1];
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

    /// The Laplacian shortcut against the SVD of Eq. "eq:sinvPD2" computed directly.
    #[test]
    fn shortcut_matches_svd_construction() {
        let cases: [[f64; 6]; 6] = [
            [4.0, 9.0, 2.5, 16.0, 5.0, 7.0],
            [0.0, 9.0, 2.5, 0.0, 0.0, 7.0],
            [4.0, 0.0, 0.0, 0.0, 0.0, 7.0],
            [0.3, 0.2, 0.0, 0.1, 0.0, 0.4],
            [100.0, 0.5, 0.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
        ];
        for w in cases {
            let p = projections(&w, 1.5);
            let rank = p.rank;
            let l = mtwm(&w);
            let eig = SymmetricEigen::new(l);
            let mut order = [0usize, 1, 2, 3];
            order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
            let mut pinv = Matrix4::zeros();
            for &o in order.iter().take(rank) {
                let v = eig.eigenvectors.column(o);
                pinv += v * v.transpose() / eig.eigenvalues[o];
            }
            let expect_gd = i6(&pinv, &w);
            let expect_pd = i6(&pinv_pd_from_svd(&l, rank, 2.25), &w);
            assert!((p.i_gd6 - expect_gd).abs().max() < 1e-9, "{w:?}");
            assert!((p.i_pd6 - expect_pd).abs().max() < 1e-9, "{w:?}");
            let m = crate::geometry::m_matrix();
            let i4 = crate::geometry::m_dagger() * expect_gd * m;
            assert!((p.i_gd4 - i4).abs().max() < 1e-9, "{w:?}");
        }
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
