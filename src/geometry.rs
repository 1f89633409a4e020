//! Array geometry of the four-telescope fringe tracker (Sect. "sec:control1").
//!
//! Beams 1..4 are the GRAVITY inputs GV1..GV4; in code they are indices 0..4. Baselines are in the
//! fixed order 12, 13, 14, 23, 24, 34 and triangles 123, 124, 134, 234 (DESIGN.md §3).
//!
//! - `OPD = M P` with Eq. "eq:Mmatrix": `OPD_ij = P_j − P_i`.
//! - `M† = Mᵀ/4` (the pseudo-inverse of `M`; `M† M = I − 11ᵀ/4`).
//! - Closure phase `Θ_ijk = Φ_ij + Φ_jk − Φ_ik` (bispectrum `Γ_ij Γ_jk Γ_ik*`).
//! - Reference vectors of Eq. "eq:RefPD"/"eq:RefGD" ([`reference_vector`]).
//! - Detector region names such as `34-A-C` ([`parse_regname`]): a region whose ports are reversed
//!   (`32`) belongs to canonical baseline 23 with its phase sign reversed.

use nalgebra::{Matrix4, Matrix4x6, Matrix6x4};
use std::f64::consts::PI;

/// Number of telescopes (beams).
pub const N_TEL: usize = 4;
/// Number of baselines.
pub const N_BASE: usize = 6;
/// Number of closure triangles.
pub const N_TRI: usize = 4;

/// Baselines as (i, j) beam indices (0-based), canonical order 12, 13, 14, 23, 24, 34.
pub const BASELINES: [(usize, usize); N_BASE] = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];

/// Baseline names in canonical order.
pub const BASELINE_NAMES: [&str; N_BASE] = ["12", "13", "14", "23", "24", "34"];

/// Triangles as (i, j, k) beam indices (0-based), canonical order 123, 124, 134, 234.
pub const TRIANGLES: [(usize, usize, usize); N_TRI] = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)];

/// Triangle names in canonical order.
pub const TRIANGLE_NAMES: [&str; N_TRI] = ["123", "124", "134", "234"];

/// For each triangle (i, j, k): the baseline indices of ij, jk and ik.
pub const TRIANGLE_BASELINES: [[usize; 3]; N_TRI] = [
    [0, 3, 1], // 12, 23, 13
    [0, 4, 2], // 12, 24, 14
    [1, 5, 2], // 13, 34, 14
    [3, 5, 4], // 23, 34, 24
];

/// Index of baseline (i, j) with i < j, both 0-based.
pub fn baseline_index(i: usize, j: usize) -> Option<usize> {
    BASELINES.iter().position(|&b| b == (i, j))
}

/// The piston-to-OPD matrix `M` of Eq. "eq:Mmatrix" (6×4): `OPD_ij = P_j − P_i`.
pub fn m_matrix() -> Matrix6x4<f64> {
    let mut m = Matrix6x4::zeros();
    for (b, &(i, j)) in BASELINES.iter().enumerate() {
        m[(b, i)] = -1.0;
        m[(b, j)] = 1.0;
    }
    m
}

/// The pseudo-inverse `M† = Mᵀ/4` (4×6).
pub fn m_dagger() -> Matrix4x6<f64> {
    m_matrix().transpose() / 4.0
}

/// `OPD = M P` without building the matrix.
#[inline]
pub fn pistons_to_opd(p: &[f64; N_TEL]) -> [f64; N_BASE] {
    let mut o = [0.0; N_BASE];
    for (b, &(i, j)) in BASELINES.iter().enumerate() {
        o[b] = p[j] - p[i];
    }
    o
}

/// `P = M† OPD` without building the matrix.
#[inline]
pub fn opd_to_pistons(o: &[f64; N_BASE]) -> [f64; N_TEL] {
    let mut p = [0.0; N_TEL];
    for (b, &(i, j)) in BASELINES.iter().enumerate() {
        p[i] -= o[b];
        p[j] += o[b];
    }
    p.map(|x| x / 4.0)
}

/// `M† M = I − 11ᵀ/4`: the projector onto piston space without the global piston.
pub fn piston_projector() -> Matrix4<f64> {
    Matrix4::identity() - Matrix4::from_element(0.25)
}

/// Closure phases `Θ_ijk = Φ_ij + Φ_jk − Φ_ik` of six baseline phases (not wrapped).
pub fn closures(phi: &[f64; N_BASE]) -> [f64; N_TRI] {
    let mut t = [0.0; N_TRI];
    for (k, &[ij, jk, ik]) in TRIANGLE_BASELINES.iter().enumerate() {
        t[k] = phi[ij] + phi[jk] - phi[ik];
    }
    t
}

/// Reference vector of Eq. "eq:RefPD" / "eq:RefGD" for closure phases `theta` (order 123, 124, 134,
/// 234) when triangle `dropped` (the noisiest) is left out. The three closures kept are applied on the
/// edges of the dropped triangle, so that the vector reproduces each of the three closures it uses.
pub fn reference_vector(theta: &[f64; N_TRI], dropped: usize) -> [f64; N_BASE] {
    let [t123, t124, t134, t234] = *theta;
    match dropped {
        0 => [t124, t134, 0.0, t234, 0.0, 0.0],
        1 => [t123, 0.0, -t134, 0.0, -t234, 0.0],
        2 => [0.0, -t123, -t124, 0.0, 0.0, t234],
        _ => [0.0, 0.0, 0.0, t123, t124, t134],
    }
}

/// Wrap an angle to `[−π, π)`.
#[inline]
pub fn wrap(x: f64) -> f64 {
    if (-PI..PI).contains(&x) {
        return x;
    }
    let y = x - 2.0 * PI * ((x + PI) / (2.0 * PI)).floor();
    // Rounding can land exactly on π (or just below −π) for inputs near an odd multiple of π.
    if y >= PI {
        y - 2.0 * PI
    } else if y < -PI {
        y + 2.0 * PI
    } else {
        y
    }
}

/// One ABCD output of a detector region, parsed from its `REGNAME`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RegionName {
    /// Canonical baseline index (0..6).
    pub baseline: usize,
    /// +1 when the ports are in canonical order (`12`), −1 when reversed (`21`): the region
    /// measures the complex conjugate of the canonical coherent flux.
    pub sign: i8,
    /// Output letter A..D as 0..3.
    pub output: u8,
    /// Polarization suffix: None for combined, Some('S') or Some('P') in split mode.
    pub polarization: Option<char>,
}

/// Parse a `REGNAME` like `34-A-C`, `32-B-C`, `12-D-S` (pair, output, polarization/combined).
pub fn parse_regname(name: &str) -> Result<RegionName, String> {
    let name = name.trim();
    let parts: Vec<&str> = name.split('-').collect();
    if parts.len() < 2 {
        return Err(format!(
            "region name {name:?} is not of the form 'ij-X[-P]'"
        ));
    }
    let pair = parts[0].as_bytes();
    if pair.len() != 2 {
        return Err(format!(
            "region name {name:?}: pair {:?} is not two beams",
            parts[0]
        ));
    }
    let beam = |c: u8| -> Result<usize, String> {
        match c {
            b'1'..=b'4' => Ok((c - b'1') as usize),
            _ => Err(format!(
                "region name {name:?}: beam {:?} is not 1..4",
                c as char
            )),
        }
    };
    let (a, b) = (beam(pair[0])?, beam(pair[1])?);
    if a == b {
        return Err(format!(
            "region name {name:?}: a pair needs two different beams"
        ));
    }
    let (i, j, sign) = if a < b { (a, b, 1) } else { (b, a, -1) };
    let baseline = baseline_index(i, j).expect("i < j < 4 is always a baseline");
    let output = match parts[1] {
        "A" => 0,
        "B" => 1,
        "C" => 2,
        "D" => 3,
        other => {
            return Err(format!(
                "region name {name:?}: output {other:?} is not A..D"
            ))
        }
    };
    let polarization = match parts.get(2).copied() {
        None | Some("C") => None,
        Some("S") => Some('S'),
        Some("P") => Some('P'),
        Some(other) => {
            return Err(format!(
                "region name {name:?}: polarization {other:?} is not C, S or P"
            ))
        }
    };
    Ok(RegionName {
        baseline,
        sign,
        output,
        polarization,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn m_dagger_m_is_piston_projector() {
        let p = m_dagger() * m_matrix();
        assert!((p - piston_projector()).abs().max() < 1e-15);
        // The pseudo-inverse is Mᵀ/4 because MᵀM = 4I − 11ᵀ.
        let mtm = m_matrix().transpose() * m_matrix();
        let expect = Matrix4::identity() * 4.0 - Matrix4::from_element(1.0);
        assert!((mtm - expect).abs().max() < 1e-15);
    }

    #[test]
    fn m_sign_convention() {
        // Φ_ij increases when beam j's piston increases.
        let o = pistons_to_opd(&[0.0, 1.0, 0.0, 0.0]);
        assert_eq!(o, [1.0, 0.0, 0.0, -1.0, -1.0, 0.0]);
        let p = [0.3, -1.2, 2.0, 0.7];
        let via_matrix = m_matrix() * nalgebra::Vector4::from(p);
        let fast = pistons_to_opd(&p);
        for b in 0..6 {
            assert!((via_matrix[b] - fast[b]).abs() < 1e-15);
        }
        let back = opd_to_pistons(&fast);
        let mean = p.iter().sum::<f64>() / 4.0;
        for t in 0..4 {
            assert!((back[t] - (p[t] - mean)).abs() < 1e-15);
        }
    }

    #[test]
    fn reference_vectors_reproduce_their_closures() {
        let theta = [0.3, -0.7, 1.1, 0.25];
        for dropped in 0..4 {
            let r = reference_vector(&theta, dropped);
            let c = closures(&r);
            for t in 0..4 {
                if t != dropped {
                    assert!(
                        (c[t] - theta[t]).abs() < 1e-15,
                        "dropped {dropped}, triangle {t}"
                    );
                }
            }
        }
    }

    #[test]
    fn closures_of_piston_opd_vanish() {
        let o = pistons_to_opd(&[0.1, 2.0, -3.0, 0.5]);
        for c in closures(&o) {
            assert!(c.abs() < 1e-15);
        }
    }

    #[test]
    fn wrap_range() {
        for &x in &[0.0, PI, -PI, 3.0 * PI, -1e-18, 7.5, -7.5, 1e6] {
            let w = wrap(x);
            assert!((-PI..PI).contains(&w), "{x} -> {w}");
            assert!(
                ((x - w) / (2.0 * PI)).fract().abs() < 1e-9
                    || ((x - w) / (2.0 * PI)).fract().abs() > 1.0 - 1e-9
            );
        }
    }

    #[test]
    fn regnames() {
        let r = parse_regname("34-A-C").unwrap();
        assert_eq!(
            (r.baseline, r.sign, r.output, r.polarization),
            (5, 1, 0, None)
        );
        let r = parse_regname("32-B-C").unwrap();
        assert_eq!((r.baseline, r.sign, r.output), (3, -1, 1));
        let r = parse_regname("21-D-S").unwrap();
        assert_eq!(
            (r.baseline, r.sign, r.output, r.polarization),
            (0, -1, 3, Some('S'))
        );
        assert!(parse_regname("35-A-C").is_err());
        assert!(parse_regname("33-A-C").is_err());
        assert!(parse_regname("12-E-C").is_err());
        assert!(parse_regname("12").is_err());
    }
}
