//! π-modulation debiasing of the FT visibilities (DESIGN.md §5 "π-modulation debiasing", §10
//! "Analysis"; paper Sect. "sec:fringe", Eq. "eq:seq").
//!
//! During each science DIT the FT adds one of the four piston patterns of Eq. "eq:seq"
//! ([`crate::rt::gd::MODULATION_PATTERNS`]) to its command; on baseline `b = (i, j)` the pattern
//! `k` shifts the fringe phase by `φ_{k,b} = (M u_mod,k)_b = u_mod,k[j] − u_mod,k[i]` (0 or ±π
//! for the patterns of Eq. "eq:seq": every baseline sees two patterns at 0 and two at ±π). A
//! coherent flux measured during pattern `k` is `Γ̂_k = Γ e^{iφ_k} + b` with `b` an additive
//! complex bias common to the patterns (detector crosstalk, P2VM leakage of the fluxes into the
//! coherent terms). This module averages within each pattern, de-rotates each mean by its known
//! offset and averages the patterns with **equal weight**:
//!
//! `Γ = mean_k e^{−iφ_k} ⟨Γ̂⟩_k`, `V = Γ / mean_k ⟨√(F_i F_j)⟩_k`.
//!
//! For a 0/π pair this is `(Γ̂_0 − Γ̂_π)/2`: the bias, the same in both, cancels because
//! `mean_k e^{−iφ_k} = 0` on every baseline. (De-rotating *and then* subtracting would bring the
//! bias back; this module does only the de-rotation.) The weights are equal whatever the number
//! of DITs per pattern: unequal weights would leave `b·Σ_k w_k e^{−iφ_k} ≠ 0`.
//!
//! # Estimators (what each number is)
//!
//! - **Per science frame (raw, [`FrameVis`])**: DITs are grouped by the science frame index
//!   the caller gives (`replay`: the recorded loop's, `crate::replay::DitRecord::science_frame`);
//!   the frame's modulation phase is `M u_mod` of the DITs it holds (`replay`: the recorded
//!   pattern). If its DITs do not all share one `u_mod` (a pattern change inside a frame), the
//!   majority pattern is the frame's pattern, the other DITs are left out of every average and
//!   counted ([`FrameVis::n_other_pattern`]) and a note is added to [`VisResult::notes`].
//!   `⟨Γ⟩`, `⟨F⟩`, `⟨√(F_i F_j)⟩` and `⟨F_i F_j⟩` are plain means over the frame's DITs;
//!   raw `V = ⟨Γ⟩/⟨√(F_i F_j)⟩` (it still carries the modulation rotation `e^{iφ_k}` and the
//!   bias); `|V|² = |⟨Γ⟩|²/⟨F_i F_j⟩`: the noise bias of `⟨|Γ|²⟩` cannot be removed here (the
//!   per-DIT noise variance is not provided), so `|⟨Γ⟩|²` is used, which carries a positive bias
//!   equal to the variance of the mean (it falls as `1/n_DIT`); closure phases are
//!   `arg ⟨Γ_ij Γ_jk Γ_ik*⟩`, the bispectrum averaged per DIT (independent of the piston
//!   modulation, whose closure is zero).
//! - **Per cycle ([`VisResult::cycles`])**: four consecutive science frames (consecutive indices)
//!   whose patterns are four distinct ones; cycles do not overlap (after a cycle the search
//!   restarts at the next frame; a frame that cannot start a cycle is skipped). Each frame is one
//!   pattern mean.
//! - **Exposure ([`VisResult::exposure`])**: the DITs of all frames with the same pattern are
//!   averaged together (DIT-weighted within the pattern), then the four pattern means are
//!   de-rotated and averaged with equal weight; only when exactly four distinct patterns are
//!   present (else `None`, and [`VisResult::exposure_note`] says why).
//! - Debiased amplitudes are normalised by `mean_k ⟨√(F_i F_j)⟩_k` over the same frames (so a
//!   constant `V` with a fluctuating flux is recovered exactly), `|V|² = |Γ|²/mean_k ⟨F_i F_j⟩_k`
//!   (the same noise-bias caveat as above), debiased closure phases
//!   `arg(V_ij V_jk V_ik*)` of the debiased visibilities.
//! - **Errors**: from the scatter of the DITs. Per pattern mean, the variance of the mean
//!   `σ²_k = Σ|Γ − ⟨Γ⟩|²/((n−1) n)` (both quadratures together); the debiased `σ² = Σ_k σ²_k/16`.
//!   Amplitude and phase errors assume circular scatter: `σ_amp = √(σ²/2)/norm`,
//!   `σ_φ = √(σ²/2)/|Γ|` (rad); `σ_|V|² = 2|Γ|√(σ²/2)/⟨F_iF_j⟩`; closure phase errors add the
//!   three phase variances. The DIT scatter includes the residual fringe motion, so these are
//!   conservative. With one DIT per pattern they are `NaN`.
//! - **Invalid DITs**: a DIT with `valid == false`, any non-finite Γ or F, or arrays of the wrong
//!   length is skipped and counted ([`FrameVis::n_skipped`], [`VisResult::n_skipped`],
//!   [`VisResult::n_bad_length`]); it does not count towards the frame's pattern.
//! - **Chromatic phase** ([`VisAccumulator::with_wavelengths`]): `u_mod` is in radians at λ0; the
//!   piezo moves an OPD, so channel `c` at `λ_c` sees `φ λ0/λ_c`. By default the phase at λ0 is
//!   used for every channel (what the core assumes); with the wavelengths the de-rotation uses
//!   `φ λ0/λ_c`, which recovers the signal exactly but leaves `b·mean_k e^{−iφ_k λ0/λ_c}` of the
//!   bias away from λ0. [`DebiasedVis::bias_leak`] gives `|mean_k e^{−iφ_{k,b,c}}|` per baseline
//!   and channel: 0 means the bias cancels exactly.
//!
//! Memory: one open frame (with one accumulator per distinct `u_mod` seen in it), the last four
//! closed frames (the next cycle's candidates), one pool per pattern for the exposure, and the
//! results per cycle; nothing per DIT is kept. The closed frames themselves wait for
//! [`VisAccumulator::take_frames`] (replay writes them to disk as they come, [`FrameVis::encode`])
//! or [`VisAccumulator::finish`].
//!
//! Layout of the arrays: `nk = nwave · npol` channels, `k = channel + nwave · pol`; per
//! baseline `b·nk + k` (baselines 12, 13, 14, 23, 24, 34), per telescope `t·nk + k`, per
//! triangle `tri·nk + k` (triangles 123, 124, 134, 234).

use crate::geometry::{pistons_to_opd, BASELINES, N_BASE, N_TEL, N_TRI, TRIANGLE_BASELINES};
use crate::rt::estimators::is_left_out;
use crate::rt::gd::MODULATION_PATTERNS;
use num_complex::Complex64;
use wide::f64x2;

/// Two modulation phase vectors closer than this on every baseline (rad) are one pattern.
pub const PATTERN_TOLERANCE_RAD: f64 = 1e-3;

/// Errors of the accumulator's set-up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DebiasError {
    /// The wavelengths do not describe the channels.
    #[error("{got} wavelengths given for {nwave} spectral channels")]
    Wavelengths {
        /// Wavelengths given.
        got: usize,
        /// Channels of the accumulator.
        nwave: usize,
    },
    /// A wavelength (or λ0) is not finite and positive.
    #[error("wavelength {0} m is not finite and positive")]
    BadWavelength(f64),
}

/// `!x.is_finite()` on the bits, so that a fold of it over a DIT's values has no branch (the
/// compiler vectorises it; `all(is_finite)` stops at the first and tests value by value).
fn not_finite(x: f64) -> bool {
    const EXPONENT: u64 = 0x7ff0_0000_0000_0000;
    x.to_bits() & EXPONENT == EXPONENT
}

/// Running sums over the DITs of one pattern within one science frame.
#[derive(Debug, Clone)]
struct Sums {
    n: u64,
    gamma: Vec<Complex64>,
    gamma2: Vec<f64>,
    flux: Vec<f64>,
    flux2: Vec<f64>,
    sqff: Vec<f64>,
    ff: Vec<f64>,
    bis: Vec<Complex64>,
    bis2: Vec<f64>,
    /// DITs in which the core left a (baseline, channel) out (its Γ exactly 0: the outputs left
    /// did not measure it). Such an entry's mean would be biased towards 0: it is NaN instead.
    left_out: Vec<u64>,
}

impl Sums {
    fn new(nk: usize) -> Sums {
        Sums {
            n: 0,
            gamma: vec![Complex64::new(0.0, 0.0); N_BASE * nk],
            gamma2: vec![0.0; N_BASE * nk],
            flux: vec![0.0; N_TEL * nk],
            flux2: vec![0.0; N_TEL * nk],
            sqff: vec![0.0; N_BASE * nk],
            ff: vec![0.0; N_BASE * nk],
            bis: vec![Complex64::new(0.0, 0.0); N_TRI * nk],
            bis2: vec![0.0; N_TRI * nk],
            left_out: vec![0; N_BASE * nk],
        }
    }

    fn add(&mut self, nk: usize, gamma: &[Complex64], flux: &[f64]) {
        // The FT's six channels, combined or split: the same sums on arrays of a length known
        // when compiling, which LLVM unrolls and vectorises without the run-time overlap
        // checks and remainder loops that slices of length `nk` cost on every DIT.
        match nk {
            6 => self.add_fixed::<6>(gamma, flux),
            12 => self.add_fixed::<12>(gamma, flux),
            _ => self.add_any(nk, gamma, flux),
        }
    }

    /// [`Sums::add`] for `NK` values per baseline, telescope and triangle: the same operations
    /// in the same order as [`Sums::add_any`], so the same sums bit for bit (the test
    /// `fixed_and_any_channel_counts_give_the_same_sums`).
    #[inline(always)]
    fn add_fixed<const NK: usize>(&mut self, gamma: &[Complex64], flux: &[f64]) {
        fn parts<T, const NK: usize>(v: &[T]) -> &[[T; NK]] {
            v.as_chunks::<NK>().0
        }
        fn parts_mut<T, const NK: usize>(v: &mut [T]) -> &mut [[T; NK]] {
            v.as_chunks_mut::<NK>().0
        }
        self.n += 1;
        let g: &[[Complex64; NK]] = parts(gamma);
        let f: &[[f64; NK]] = parts(flux);
        let (sg, sg2, sl) = (
            parts_mut::<_, NK>(&mut self.gamma),
            parts_mut::<_, NK>(&mut self.gamma2),
            parts_mut::<_, NK>(&mut self.left_out),
        );
        // Γ as (re, im) vectors: Σ Γ one vector addition per value; |Γ|² = re² + im² for two
        // channels at once from their squares, as `norm_sqr` adds them.
        let v = |c: Complex64| f64x2::new([c.re, c.im]);
        for b in 0..N_BASE {
            for k in (0..NK).step_by(2) {
                let (x0, x1) = (g[b][k], g[b][k + 1]);
                let ([r0, i0], [r1, i1]) = (
                    (v(sg[b][k]) + v(x0)).to_array(),
                    (v(sg[b][k + 1]) + v(x1)).to_array(),
                );
                sg[b][k] = Complex64::new(r0, i0);
                sg[b][k + 1] = Complex64::new(r1, i1);
                let ([q0r, q0i], [q1r, q1i]) =
                    ((v(x0) * v(x0)).to_array(), (v(x1) * v(x1)).to_array());
                let norm = f64x2::new([q0r, q1r]) + f64x2::new([q0i, q1i]);
                let [n0, n1] = (f64x2::new([sg2[b][k], sg2[b][k + 1]]) + norm).to_array();
                sg2[b][k] = n0;
                sg2[b][k + 1] = n1;
                sl[b][k] += u64::from(is_left_out(x0));
                sl[b][k + 1] += u64::from(is_left_out(x1));
            }
        }
        let (sf, sf2) = (
            parts_mut::<_, NK>(&mut self.flux),
            parts_mut::<_, NK>(&mut self.flux2),
        );
        for t in 0..N_TEL {
            for k in 0..NK {
                let x = f[t][k];
                sf[t][k] += x;
                sf2[t][k] += x * x;
            }
        }
        let (ff, sqff) = (
            parts_mut::<_, NK>(&mut self.ff),
            parts_mut::<_, NK>(&mut self.sqff),
        );
        // Two channels to a vector (`f64x2`): LLVM leaves the square roots and the complex
        // products scalar otherwise.
        const { assert!(NK.is_multiple_of(2)) };
        let pair = |v: &[f64; NK], k: usize| f64x2::new([v[k], v[k + 1]]);
        let add_to = |v: &mut [f64; NK], k: usize, x: f64x2| {
            let [a, b] = (pair(v, k) + x).to_array();
            v[k] = a;
            v[k + 1] = b;
        };
        for (b, &(i, j)) in BASELINES.iter().enumerate() {
            for k in (0..NK).step_by(2) {
                let p = pair(&f[i], k) * pair(&f[j], k);
                add_to(&mut ff[b], k, p);
                // √|p| with the sign of p: `p.signum() · √|p|`, bit for bit, for every p but
                // NaN (the fluxes are finite here, `VisAccumulator::push`).
                let signed_root = p.abs().sqrt() | (p & f64x2::splat(-0.0));
                add_to(&mut sqff[b], k, signed_root);
            }
        }
        let (bis, bis2) = (
            parts_mut::<_, NK>(&mut self.bis),
            parts_mut::<_, NK>(&mut self.bis2),
        );
        let re = |v: &[Complex64; NK], k: usize| f64x2::new([v[k].re, v[k + 1].re]);
        let im = |v: &[Complex64; NK], k: usize| f64x2::new([v[k].im, v[k + 1].im]);
        for (t, &[ij, jk, ik]) in TRIANGLE_BASELINES.iter().enumerate() {
            let (a, b, c) = (&g[ij], &g[jk], &g[ik]);
            for k in (0..NK).step_by(2) {
                // `a · b · conj(c)` as num-complex multiplies: (a·b) first, then by (cᵣ, −cᵢ).
                let (ar, ai, br, bi) = (re(a, k), im(a, k), re(b, k), im(b, k));
                let (x, y) = (ar * br - ai * bi, ar * bi + ai * br);
                let (cr, ci) = (re(c, k), -im(c, k));
                let (br_, bi_) = (x * cr - y * ci, x * ci + y * cr);
                let s = &mut bis[t];
                let (sr, si) = (re(s, k) + br_, im(s, k) + bi_);
                let ([r0, r1], [i0, i1]) = (sr.to_array(), si.to_array());
                s[k] = Complex64::new(r0, i0);
                s[k + 1] = Complex64::new(r1, i1);
                add_to(&mut bis2[t], k, br_ * br_ + bi_ * bi_);
            }
        }
    }

    /// [`Sums::add`] for any number of values per baseline, telescope and triangle.
    fn add_any(&mut self, nk: usize, gamma: &[Complex64], flux: &[f64]) {
        self.n += 1;
        // Slices of one baseline, telescope or triangle (`nk` values) zipped together: the
        // same sums as indexing, without a bounds check per value.
        for (((s, s2), l), &g) in self
            .gamma
            .iter_mut()
            .zip(&mut self.gamma2)
            .zip(&mut self.left_out)
            .zip(gamma)
        {
            *s += g;
            *s2 += g.norm_sqr();
            *l += u64::from(is_left_out(g));
        }
        for ((s, s2), &f) in self.flux.iter_mut().zip(&mut self.flux2).zip(flux) {
            *s += f;
            *s2 += f * f;
        }
        fn part<T>(v: &[T], i: usize, nk: usize) -> &[T] {
            &v[i * nk..(i + 1) * nk]
        }
        for (b, &(i, j)) in BASELINES.iter().enumerate() {
            let ff = &mut self.ff[b * nk..(b + 1) * nk];
            let sqff = &mut self.sqff[b * nk..(b + 1) * nk];
            for (((ff, sq), &fi), &fj) in ff
                .iter_mut()
                .zip(sqff)
                .zip(part(flux, i, nk))
                .zip(part(flux, j, nk))
            {
                let p = fi * fj;
                *ff += p;
                // A negative product (noise on a faint beam) has no square root: its sign is kept
                // so that the mean stays unbiased around zero flux.
                *sq += p.signum() * p.abs().sqrt();
            }
        }
        for (t, &[ij, jk, ik]) in TRIANGLE_BASELINES.iter().enumerate() {
            let bis = &mut self.bis[t * nk..(t + 1) * nk];
            let bis2 = &mut self.bis2[t * nk..(t + 1) * nk];
            let g = part(gamma, ij, nk)
                .iter()
                .zip(part(gamma, jk, nk))
                .zip(part(gamma, ik, nk));
            for ((s, s2), ((&a, &b), &c)) in bis.iter_mut().zip(bis2).zip(g) {
                let bsp = a * b * c.conj();
                *s += bsp;
                *s2 += bsp.norm_sqr();
            }
        }
    }
}

/// The science frame being accumulated.
#[derive(Debug, Clone)]
struct OpenFrame {
    science_frame: u64,
    t_first: f64,
    t_last: f64,
    n_pushed: u64,
    n_skipped: u64,
    /// One accumulator per distinct `u_mod` seen in the frame.
    groups: Vec<([f64; N_TEL], Sums)>,
}

/// Streaming accumulator of visibilities per science frame, cycle and exposure (see the
/// module documentation for the estimators).
#[derive(Debug, Clone)]
pub struct VisAccumulator {
    nwave: usize,
    npol: usize,
    /// Phase scale per channel (`λ0/λ_c`, or 1).
    scale: Vec<f64>,
    open: Option<OpenFrame>,
    /// Closed frames not yet taken by [`VisAccumulator::take_frames`].
    frames: Vec<FrameVis>,
    /// Closed frames so far (taken or not).
    n_frames: usize,
    /// The last (up to four) frames, as pattern means and spans: the candidates for the next
    /// cycle.
    window: Vec<(PatternMean, FrameSpan)>,
    /// Cycles not yet taken by [`VisAccumulator::take_cycles`].
    cycles: Vec<DebiasedVis>,
    /// Cycles so far (taken or not).
    n_cycles: usize,
    /// The exposure's frames pooled per pattern, in order of first appearance.
    pools: Vec<PatternPool>,
    exposure_span: Option<FrameSpan>,
    notes: Vec<String>,
    n_skipped: u64,
    n_bad_length: u64,
}

/// What a debiased result says of the frames it comes from.
#[derive(Debug, Clone, Copy)]
struct FrameSpan {
    first_frame: u64,
    last_frame: u64,
    /// Start of the first frame and end of the last (s).
    t0: f64,
    t1: f64,
    n_frames: usize,
    n_dit: usize,
    int_time_s: f64,
}

impl FrameSpan {
    fn of(f: &FrameVis) -> FrameSpan {
        FrameSpan {
            first_frame: f.science_frame,
            last_frame: f.science_frame,
            t0: f.time_s - 0.5 * f.int_time_s,
            t1: f.time_s + 0.5 * f.int_time_s,
            n_frames: 1,
            n_dit: f.n_dit,
            int_time_s: f.int_time_s,
        }
    }

    /// `self` followed by `g`.
    fn then(self, g: FrameSpan) -> FrameSpan {
        FrameSpan {
            last_frame: g.last_frame,
            t1: g.t1,
            n_frames: self.n_frames + g.n_frames,
            n_dit: self.n_dit + g.n_dit,
            int_time_s: self.int_time_s + g.int_time_s,
            ..self
        }
    }
}

/// The frames of one pattern merged one at a time: DIT-weighted means, and the DITs' pooled sum
/// of squared deviations `Σ_f [(n_f − 1) s²_f + n_f |m_f − m|²]`, merged with Chan et al.'s
/// update `M2 = M2_a + M2_b + |m_b − m_a|² n_a n_b / n` so that no frame is kept.
#[derive(Debug, Clone)]
struct PatternPool {
    phase: [f64; N_BASE],
    n: f64,
    gamma: Vec<Complex64>,
    gamma_m2: Vec<f64>,
    flux: Vec<f64>,
    flux_m2: Vec<f64>,
    norm: Vec<f64>,
    ff: Vec<f64>,
}

impl PatternPool {
    fn new(f: &FrameVis) -> PatternPool {
        let z = |v: &Vec<f64>| vec![0.0; v.len()];
        let mut p = PatternPool {
            phase: f.modulation_phase,
            n: 0.0,
            gamma: vec![Complex64::new(0.0, 0.0); f.gamma_mean.len()],
            gamma_m2: z(&f.gamma_var),
            flux: z(&f.flux_mean),
            flux_m2: z(&f.flux_var),
            norm: z(&f.norm),
            ff: z(&f.ff_mean),
        };
        p.add(f);
        p
    }

    fn add(&mut self, f: &FrameVis) {
        let nb = f.n_dit as f64;
        let n = self.n + nb;
        if nb == 0.0 {
            return;
        }
        let (wa, wb) = (self.n / n, nb / n);
        let cross = self.n * nb / n;
        let within = |var: f64| if f.n_dit >= 2 { (nb - 1.0) * var } else { 0.0 };
        for i in 0..self.gamma.len() {
            let d = f.gamma_mean[i] - self.gamma[i];
            self.gamma_m2[i] += within(f.gamma_var[i]) + d.norm_sqr() * cross;
            self.gamma[i] = self.gamma[i] * wa + f.gamma_mean[i] * wb;
            self.norm[i] = self.norm[i] * wa + f.norm[i] * wb;
            self.ff[i] = self.ff[i] * wa + f.ff_mean[i] * wb;
        }
        for i in 0..self.flux.len() {
            let d = f.flux_mean[i] - self.flux[i];
            self.flux_m2[i] += within(f.flux_var[i]) + d * d * cross;
            self.flux[i] = self.flux[i] * wa + f.flux_mean[i] * wb;
        }
        self.n = n;
    }

    fn mean(&self) -> PatternMean {
        let n = self.n;
        let var_mean = |m2: &f64| {
            if n < 2.0 {
                f64::NAN
            } else {
                m2 / (n - 1.0) / n
            }
        };
        PatternMean {
            phase: self.phase,
            gamma: self.gamma.clone(),
            gamma_var_mean: self.gamma_m2.iter().map(var_mean).collect(),
            norm: self.norm.clone(),
            ff: self.ff.clone(),
            flux: self.flux.clone(),
            flux_var_mean: self.flux_m2.iter().map(var_mean).collect(),
        }
    }
}

/// Raw visibilities of one science frame (one modulation pattern).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameVis {
    /// Science frame index.
    pub science_frame: u64,
    /// Middle of the frame's DITs (s since acquisition start).
    pub time_s: f64,
    /// Span of the frame's DITs plus one DIT period (s); 0 for a single DIT.
    pub int_time_s: f64,
    /// DITs averaged.
    pub n_dit: usize,
    /// DITs skipped (invalid or non-finite Γ or F).
    pub n_skipped: usize,
    /// Valid DITs left out because their `u_mod` was not the frame's majority pattern.
    pub n_other_pattern: usize,
    /// The frame's modulation command (rad per beam).
    pub u_mod: [f64; N_TEL],
    /// Modulation phase per baseline `(M u_mod)_b` (rad at λ0).
    pub modulation_phase: [f64; N_BASE],
    /// Index of the pattern in [`MODULATION_PATTERNS`] (Eq. "eq:seq") when `u_mod` is one of them.
    pub pattern: Option<usize>,
    /// `⟨Γ⟩` per `(b, k)`.
    pub gamma_mean: Vec<Complex64>,
    /// Per-DIT variance of Γ, `Σ|Γ − ⟨Γ⟩|²/(n − 1)` per `(b, k)` (NaN for one DIT).
    pub gamma_var: Vec<f64>,
    /// `⟨F⟩` per `(t, k)`.
    pub flux_mean: Vec<f64>,
    /// Per-DIT variance of F per `(t, k)` (NaN for one DIT).
    pub flux_var: Vec<f64>,
    /// `⟨√(F_i F_j)⟩` per `(b, k)`.
    pub norm: Vec<f64>,
    /// `⟨F_i F_j⟩` per `(b, k)`.
    pub ff_mean: Vec<f64>,
    /// Raw visibility `⟨Γ⟩/⟨√(F_i F_j)⟩` per `(b, k)` (modulation rotation and bias included).
    pub vis: Vec<Complex64>,
    /// `|V|` per `(b, k)`.
    pub vis_amp: Vec<f64>,
    /// Error of `|V|`.
    pub vis_amp_err: Vec<f64>,
    /// `arg V` per `(b, k)` (rad).
    pub vis_phi: Vec<f64>,
    /// Error of `arg V` (rad).
    pub vis_phi_err: Vec<f64>,
    /// `|⟨Γ⟩|²/⟨F_i F_j⟩` per `(b, k)`.
    pub vis2: Vec<f64>,
    /// Error of `vis2`.
    pub vis2_err: Vec<f64>,
    /// `⟨Γ_ij Γ_jk Γ_ik*⟩` per `(triangle, k)`.
    pub bispectrum: Vec<Complex64>,
    /// Closure phase `arg ⟨Γ_ij Γ_jk Γ_ik*⟩` per `(triangle, k)` (rad).
    pub t3_phi: Vec<f64>,
    /// Error of the closure phase (rad).
    pub t3_phi_err: Vec<f64>,
    /// `|⟨B⟩| / (⟨√FF⟩_ij ⟨√FF⟩_jk ⟨√FF⟩_ik)` per `(triangle, k)`.
    pub t3_amp: Vec<f64>,
    /// Error of `t3_amp`.
    pub t3_amp_err: Vec<f64>,
}

/// The private binary form of the scratch files (native-endian, read back by the same
/// program): a `u64`, or a length then the values.
mod scratch {
    use num_complex::Complex64;

    pub(super) fn put_u64(out: &mut Vec<u8>, x: u64) {
        out.extend_from_slice(&x.to_ne_bytes());
    }

    pub(super) fn put_f64s(out: &mut Vec<u8>, v: &[f64]) {
        put_u64(out, v.len() as u64);
        for x in v {
            out.extend_from_slice(&x.to_ne_bytes());
        }
    }

    pub(super) fn put_c64s(out: &mut Vec<u8>, v: &[Complex64]) {
        put_u64(out, v.len() as u64);
        for x in v {
            out.extend_from_slice(&x.re.to_ne_bytes());
            out.extend_from_slice(&x.im.to_ne_bytes());
        }
    }

    pub(super) fn u64(b: &mut &[u8]) -> Option<u64> {
        let (h, t) = b.split_first_chunk::<8>()?;
        *b = t;
        Some(u64::from_ne_bytes(*h))
    }

    /// The `n` values of `size` bytes at the front of `b` (advancing it).
    fn values<'a>(b: &mut &'a [u8], size: usize) -> Option<std::slice::ChunksExact<'a, u8>> {
        let n = usize::try_from(u64(b)?).ok()?;
        let (values, rest) = b.split_at_checked(n.checked_mul(size)?)?;
        *b = rest;
        Some(values.chunks_exact(size))
    }

    fn f64_at(c: &[u8], at: usize) -> f64 {
        let mut x = [0; 8];
        x.copy_from_slice(&c[at..at + 8]);
        f64::from_ne_bytes(x)
    }

    // Collected from an iterator of known length, each vector is made at its length.
    pub(super) fn f64s(b: &mut &[u8]) -> Option<Vec<f64>> {
        Some(values(b, 8)?.map(|c| f64_at(c, 0)).collect())
    }

    pub(super) fn c64s(b: &mut &[u8]) -> Option<Vec<Complex64>> {
        Some(
            values(b, 16)?
                .map(|c| Complex64::new(f64_at(c, 0), f64_at(c, 8)))
                .collect(),
        )
    }

    /// `N` values written by [`put_f64s`].
    pub(super) fn array<const N: usize>(b: &mut &[u8]) -> Option<[f64; N]> {
        let values = values(b, 8)?;
        if values.len() != N {
            return None;
        }
        let mut a = [0.0; N];
        for (x, c) in a.iter_mut().zip(values) {
            *x = f64_at(c, 0);
        }
        Some(a)
    }
}

impl FrameVis {
    /// Appends the frame to `out` in a private binary form (native-endian, for a scratch file
    /// read back by the same program with [`FrameVis::decode`]).
    pub fn encode(&self, out: &mut Vec<u8>) {
        use scratch::{put_c64s, put_f64s, put_u64};
        put_u64(out, self.science_frame);
        put_f64s(out, &[self.time_s, self.int_time_s]);
        put_u64(out, self.n_dit as u64);
        put_u64(out, self.n_skipped as u64);
        put_u64(out, self.n_other_pattern as u64);
        put_f64s(out, &self.u_mod);
        put_f64s(out, &self.modulation_phase);
        put_u64(out, self.pattern.map_or(u64::MAX, |p| p as u64));
        put_c64s(out, &self.gamma_mean);
        for v in [
            &self.gamma_var,
            &self.flux_mean,
            &self.flux_var,
            &self.norm,
            &self.ff_mean,
        ] {
            put_f64s(out, v);
        }
        put_c64s(out, &self.vis);
        for v in [
            &self.vis_amp,
            &self.vis_amp_err,
            &self.vis_phi,
            &self.vis_phi_err,
            &self.vis2,
            &self.vis2_err,
        ] {
            put_f64s(out, v);
        }
        put_c64s(out, &self.bispectrum);
        for v in [
            &self.t3_phi,
            &self.t3_phi_err,
            &self.t3_amp,
            &self.t3_amp_err,
        ] {
            put_f64s(out, v);
        }
    }

    /// Reads one frame written by [`FrameVis::encode`] from the front of `bytes` (advancing
    /// it); `None` when `bytes` is empty or does not hold a whole frame.
    pub fn decode(bytes: &mut &[u8]) -> Option<FrameVis> {
        use scratch::{array, c64s, f64s, u64};
        let science_frame = u64(bytes)?;
        let [time_s, int_time_s] = array(bytes)?;
        let n_dit = u64(bytes)? as usize;
        let n_skipped = u64(bytes)? as usize;
        let n_other_pattern = u64(bytes)? as usize;
        let u_mod = array(bytes)?;
        let modulation_phase = array(bytes)?;
        let pattern = match u64(bytes)? {
            u64::MAX => None,
            p => Some(p as usize),
        };
        Some(FrameVis {
            science_frame,
            time_s,
            int_time_s,
            n_dit,
            n_skipped,
            n_other_pattern,
            u_mod,
            modulation_phase,
            pattern,
            gamma_mean: c64s(bytes)?,
            gamma_var: f64s(bytes)?,
            flux_mean: f64s(bytes)?,
            flux_var: f64s(bytes)?,
            norm: f64s(bytes)?,
            ff_mean: f64s(bytes)?,
            vis: c64s(bytes)?,
            vis_amp: f64s(bytes)?,
            vis_amp_err: f64s(bytes)?,
            vis_phi: f64s(bytes)?,
            vis_phi_err: f64s(bytes)?,
            vis2: f64s(bytes)?,
            vis2_err: f64s(bytes)?,
            bispectrum: c64s(bytes)?,
            t3_phi: f64s(bytes)?,
            t3_phi_err: f64s(bytes)?,
            t3_amp: f64s(bytes)?,
            t3_amp_err: f64s(bytes)?,
        })
    }
}

impl DebiasedVis {
    /// Appends the cycle to `out` in the private binary form of [`FrameVis::encode`].
    pub fn encode(&self, out: &mut Vec<u8>) {
        use scratch::{put_c64s, put_f64s, put_u64};
        put_u64(out, self.first_frame);
        put_u64(out, self.last_frame);
        put_u64(out, self.n_frames as u64);
        put_u64(out, self.n_dit as u64);
        put_f64s(out, &[self.time_s, self.int_time_s]);
        put_u64(out, self.pattern_phases.len() as u64);
        for p in &self.pattern_phases {
            put_f64s(out, p);
        }
        put_c64s(out, &self.gamma);
        for v in [
            &self.gamma_err,
            &self.norm,
            &self.ff_mean,
            &self.flux,
            &self.flux_err,
        ] {
            put_f64s(out, v);
        }
        put_c64s(out, &self.vis);
        for v in [
            &self.vis_amp,
            &self.vis_amp_err,
            &self.vis_phi,
            &self.vis_phi_err,
            &self.vis2,
            &self.vis2_err,
            &self.t3_phi,
            &self.t3_phi_err,
            &self.t3_amp,
            &self.t3_amp_err,
            &self.bias_leak,
        ] {
            put_f64s(out, v);
        }
    }

    /// Reads one cycle written by [`DebiasedVis::encode`] from the front of `bytes`
    /// (advancing it); `None` when `bytes` is empty or does not hold a whole cycle.
    pub fn decode(bytes: &mut &[u8]) -> Option<DebiasedVis> {
        use scratch::{array, c64s, f64s, u64};
        let first_frame = u64(bytes)?;
        let last_frame = u64(bytes)?;
        let n_frames = u64(bytes)? as usize;
        let n_dit = u64(bytes)? as usize;
        let [time_s, int_time_s] = array(bytes)?;
        let n_patterns = usize::try_from(u64(bytes)?).ok()?;
        // A pattern is 56 bytes: a count larger than what is left is not a cycle.
        if n_patterns > bytes.len() / 56 {
            return None;
        }
        let pattern_phases = (0..n_patterns)
            .map(|_| array(bytes))
            .collect::<Option<Vec<[f64; N_BASE]>>>()?;
        Some(DebiasedVis {
            first_frame,
            last_frame,
            n_frames,
            n_dit,
            time_s,
            int_time_s,
            pattern_phases,
            gamma: c64s(bytes)?,
            gamma_err: f64s(bytes)?,
            norm: f64s(bytes)?,
            ff_mean: f64s(bytes)?,
            flux: f64s(bytes)?,
            flux_err: f64s(bytes)?,
            vis: c64s(bytes)?,
            vis_amp: f64s(bytes)?,
            vis_amp_err: f64s(bytes)?,
            vis_phi: f64s(bytes)?,
            vis_phi_err: f64s(bytes)?,
            vis2: f64s(bytes)?,
            vis2_err: f64s(bytes)?,
            t3_phi: f64s(bytes)?,
            t3_phi_err: f64s(bytes)?,
            t3_amp: f64s(bytes)?,
            t3_amp_err: f64s(bytes)?,
            bias_leak: f64s(bytes)?,
        })
    }
}

/// Debiased visibilities of a set of frames covering the four patterns.
#[derive(Debug, Clone, PartialEq)]
pub struct DebiasedVis {
    /// First science frame used.
    pub first_frame: u64,
    /// Last science frame used.
    pub last_frame: u64,
    /// Science frames used.
    pub n_frames: usize,
    /// DITs used.
    pub n_dit: usize,
    /// Middle of the frames' span (s since acquisition start).
    pub time_s: f64,
    /// Sum of the frames' integration times (s).
    pub int_time_s: f64,
    /// Modulation phases per baseline of the four patterns, in order of first appearance (rad).
    pub pattern_phases: Vec<[f64; N_BASE]>,
    /// Debiased coherent flux `mean_k e^{−iφ_k} ⟨Γ⟩_k` per `(b, k)`.
    pub gamma: Vec<Complex64>,
    /// Its standard error `√(Σ_k σ²_k)/4` (both quadratures).
    pub gamma_err: Vec<f64>,
    /// `mean_k ⟨√(F_i F_j)⟩_k` per `(b, k)`.
    pub norm: Vec<f64>,
    /// `mean_k ⟨F_i F_j⟩_k` per `(b, k)`.
    pub ff_mean: Vec<f64>,
    /// `mean_k ⟨F⟩_k` per `(t, k)`.
    pub flux: Vec<f64>,
    /// Its standard error.
    pub flux_err: Vec<f64>,
    /// Debiased visibility `Γ / norm` per `(b, k)`.
    pub vis: Vec<Complex64>,
    /// `|V|`.
    pub vis_amp: Vec<f64>,
    /// Error of `|V|`.
    pub vis_amp_err: Vec<f64>,
    /// `arg V` (rad).
    pub vis_phi: Vec<f64>,
    /// Error of `arg V` (rad).
    pub vis_phi_err: Vec<f64>,
    /// `|Γ|²/ff_mean`.
    pub vis2: Vec<f64>,
    /// Error of `vis2`.
    pub vis2_err: Vec<f64>,
    /// Closure phase `arg(V_ij V_jk V_ik*)` per `(triangle, k)` (rad).
    pub t3_phi: Vec<f64>,
    /// Its error (rad).
    pub t3_phi_err: Vec<f64>,
    /// `|V_ij V_jk V_ik|`.
    pub t3_amp: Vec<f64>,
    /// Its error.
    pub t3_amp_err: Vec<f64>,
    /// `|mean_k e^{−iφ_{k,b,c}}|` per `(b, k)`: the fraction of an additive bias that survives
    /// (0 for the patterns of Eq. "eq:seq" at λ0).
    pub bias_leak: Vec<f64>,
}

/// Everything the accumulator produced.
#[derive(Debug, Clone, PartialEq)]
pub struct VisResult {
    /// Spectral channels.
    pub nwave: usize,
    /// Polarizations.
    pub npol: usize,
    /// Raw visibilities, one per science frame with at least one valid DIT, in order (a frame
    /// whose DITs were all skipped is left out, with a note).
    pub frames: Vec<FrameVis>,
    /// Debiased visibilities per complete cycle of four patterns.
    pub cycles: Vec<DebiasedVis>,
    /// Debiased visibilities of the whole exposure (None: see `exposure_note`).
    pub exposure: Option<DebiasedVis>,
    /// Why `exposure` is None.
    pub exposure_note: Option<String>,
    /// Notes (frames with mixed patterns, ...).
    pub notes: Vec<String>,
    /// DITs skipped in total (invalid, non-finite, wrong length).
    pub n_skipped: usize,
    /// Of those, DITs whose arrays had the wrong length.
    pub n_bad_length: usize,
}

/// One pattern's mean over some DITs: what the de-rotation consumes.
#[derive(Debug, Clone)]
struct PatternMean {
    phase: [f64; N_BASE],
    gamma: Vec<Complex64>,
    /// Variance of the mean (NaN when unknown).
    gamma_var_mean: Vec<f64>,
    norm: Vec<f64>,
    ff: Vec<f64>,
    flux: Vec<f64>,
    flux_var_mean: Vec<f64>,
}

fn same_pattern(a: &[f64], b: &[f64]) -> bool {
    a.iter()
        .zip(b)
        .all(|(x, y)| (x - y).abs() < PATTERN_TOLERANCE_RAD)
}

/// Variance of the mean from a per-DIT variance.
fn var_of_mean(var: f64, n: f64) -> f64 {
    if n >= 2.0 {
        var / n
    } else {
        f64::NAN
    }
}

impl VisAccumulator {
    /// An accumulator for `nwave` channels and `npol` polarizations (de-rotation with the phase
    /// at λ0 on every channel).
    pub fn new(nwave: usize, npol: usize) -> Self {
        VisAccumulator {
            nwave,
            npol,
            scale: vec![1.0; nwave],
            open: None,
            frames: Vec::new(),
            n_frames: 0,
            window: Vec::with_capacity(4),
            cycles: Vec::new(),
            n_cycles: 0,
            pools: Vec::new(),
            exposure_span: None,
            notes: Vec::new(),
            n_skipped: 0,
            n_bad_length: 0,
        }
    }

    /// De-rotate channel `c` by `φ λ0/λ_c` (the modulation is an OPD; see the module
    /// documentation for what this does to the bias).
    pub fn with_wavelengths(
        mut self,
        lambda0_m: f64,
        wavelengths_m: &[f64],
    ) -> Result<Self, DebiasError> {
        if wavelengths_m.len() != self.nwave {
            return Err(DebiasError::Wavelengths {
                got: wavelengths_m.len(),
                nwave: self.nwave,
            });
        }
        for &l in std::iter::once(&lambda0_m).chain(wavelengths_m) {
            if !(l.is_finite() && l > 0.0) {
                return Err(DebiasError::BadWavelength(l));
            }
        }
        self.scale = wavelengths_m.iter().map(|&l| lambda0_m / l).collect();
        Ok(self)
    }

    fn nk(&self) -> usize {
        self.nwave * self.npol
    }

    /// One DIT. `modulation_phase[b] = (M u_mod)_b` is computed here from `u_mod`.
    pub fn push(
        &mut self,
        science_frame: u64,
        time_s: f64,
        gamma: &[Complex64],
        flux: &[f64],
        u_mod: &[f64; 4],
        valid: bool,
    ) {
        if self
            .open
            .as_ref()
            .is_some_and(|f| f.science_frame != science_frame)
        {
            self.close_frame();
        }
        let nk = self.nk();
        let open = self.open.get_or_insert_with(|| OpenFrame {
            science_frame,
            t_first: time_s,
            t_last: time_s,
            n_pushed: 0,
            n_skipped: 0,
            groups: Vec::new(),
        });
        if time_s.is_finite() {
            if !open.t_first.is_finite() {
                open.t_first = time_s;
            }
            open.t_last = time_s;
        }
        open.n_pushed += 1;
        if gamma.len() != N_BASE * nk || flux.len() != N_TEL * nk {
            self.n_bad_length += 1;
            self.n_skipped += 1;
            open.n_skipped += 1;
            return;
        }
        let finite = !(gamma
            .iter()
            .fold(false, |a, g| a | not_finite(g.re) | not_finite(g.im))
            | flux.iter().fold(false, |a, &f| a | not_finite(f))
            | u_mod.iter().fold(false, |a, &u| a | not_finite(u)));
        if !valid || !finite {
            self.n_skipped += 1;
            open.n_skipped += 1;
            return;
        }
        let i = match open.groups.iter().position(|(u, _)| same_pattern(u, u_mod)) {
            Some(i) => i,
            None => {
                open.groups.push((*u_mod, Sums::new(nk)));
                open.groups.len() - 1
            }
        };
        open.groups[i].1.add(nk, gamma, flux);
    }

    /// Close the open frame into `frames`.
    fn close_frame(&mut self) {
        let Some(open) = self.open.take() else {
            return;
        };
        let nk = self.nk();
        let span = open.t_last - open.t_first;
        let int_time_s = if open.n_pushed >= 2 && span.is_finite() {
            span * open.n_pushed as f64 / (open.n_pushed - 1) as f64
        } else {
            0.0
        };
        let time_s = 0.5 * (open.t_first + open.t_last);
        // Majority pattern (first seen wins a tie).
        let best = open
            .groups
            .iter()
            .enumerate()
            .max_by(|a, b| a.1 .1.n.cmp(&b.1 .1.n).then(b.0.cmp(&a.0)))
            .map(|(i, _)| i);
        let Some(best) = best else {
            if open.n_skipped > 0 {
                self.notes.push(format!(
                    "science frame {}: all {} DITs skipped (invalid or non-finite)",
                    open.science_frame, open.n_skipped
                ));
            }
            return;
        };
        let n_other: u64 = open
            .groups
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != best)
            .map(|(_, g)| g.1.n)
            .sum();
        let (u_mod, s) = &open.groups[best];
        if n_other > 0 {
            self.notes.push(format!(
                "science frame {}: {} distinct modulation patterns; the majority ({} DITs, u_mod = {:?} rad) is used, {} DITs left out",
                open.science_frame,
                open.groups.len(),
                s.n,
                u_mod,
                n_other
            ));
        }
        let n = s.n as f64;
        let mean_c = |v: &[Complex64]| v.iter().map(|&x| x / n).collect::<Vec<_>>();
        let mean_r = |v: &[f64]| v.iter().map(|&x| x / n).collect::<Vec<_>>();
        let mut gamma_mean = mean_c(&s.gamma);
        let flux_mean = mean_r(&s.flux);
        let norm = mean_r(&s.sqff);
        let ff_mean = mean_r(&s.ff);
        let mut bispectrum = mean_c(&s.bis);
        // Entries the core left out in some DIT: no measurement (flagged downstream), and the
        // closures through them neither.
        let nan = Complex64::new(f64::NAN, f64::NAN);
        for (i, &l) in s.left_out.iter().enumerate() {
            if l > 0 {
                gamma_mean[i] = nan;
            }
        }
        for (t, tri) in TRIANGLE_BASELINES.iter().enumerate() {
            for k in 0..nk {
                if tri.iter().any(|&b| s.left_out[b * nk + k] > 0) {
                    bispectrum[t * nk + k] = nan;
                }
            }
        }
        // Unbiased per-DIT variances from the sums (clamped at 0 against rounding).
        let var = |sum2: f64, mean_sq: f64| {
            if s.n >= 2 {
                ((sum2 - n * mean_sq) / (n - 1.0)).max(0.0)
            } else {
                f64::NAN
            }
        };
        let gamma_var: Vec<f64> = (0..N_BASE * nk)
            .map(|i| var(s.gamma2[i], gamma_mean[i].norm_sqr()))
            .collect();
        let flux_var: Vec<f64> = (0..N_TEL * nk)
            .map(|i| var(s.flux2[i], flux_mean[i] * flux_mean[i]))
            .collect();
        let bis_var: Vec<f64> = (0..N_TRI * nk)
            .map(|i| var(s.bis2[i], bispectrum[i].norm_sqr()))
            .collect();
        let mut vis = Vec::with_capacity(N_BASE * nk);
        let (mut vis_amp, mut vis_amp_err, mut vis_phi, mut vis_phi_err) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut vis2, mut vis2_err) = (Vec::new(), Vec::new());
        for i in 0..N_BASE * nk {
            let v = gamma_mean[i] / norm[i];
            let s1 = (var_of_mean(gamma_var[i], n) / 2.0).sqrt();
            let g = gamma_mean[i].norm();
            vis.push(v);
            vis_amp.push(v.norm());
            vis_amp_err.push(s1 / norm[i].abs());
            vis_phi.push(v.arg());
            vis_phi_err.push(s1 / g);
            vis2.push(gamma_mean[i].norm_sqr() / ff_mean[i]);
            vis2_err.push(2.0 * g * s1 / ff_mean[i].abs());
        }
        let (mut t3_phi, mut t3_phi_err, mut t3_amp, mut t3_amp_err) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (t, &[ij, jk, ik]) in TRIANGLE_BASELINES.iter().enumerate() {
            for k in 0..nk {
                let b = bispectrum[t * nk + k];
                let s1 = (var_of_mean(bis_var[t * nk + k], n) / 2.0).sqrt();
                let den = norm[ij * nk + k] * norm[jk * nk + k] * norm[ik * nk + k];
                t3_phi.push(b.arg());
                t3_phi_err.push(s1 / b.norm());
                t3_amp.push(b.norm() / den.abs());
                t3_amp_err.push(s1 / den.abs());
            }
        }
        let pattern = MODULATION_PATTERNS
            .iter()
            .position(|p| same_pattern(p, u_mod));
        self.closed(FrameVis {
            science_frame: open.science_frame,
            time_s,
            int_time_s,
            n_dit: s.n as usize,
            n_skipped: open.n_skipped as usize,
            n_other_pattern: n_other as usize,
            u_mod: *u_mod,
            modulation_phase: pistons_to_opd(u_mod),
            pattern,
            gamma_mean,
            gamma_var,
            flux_mean,
            flux_var,
            norm,
            ff_mean,
            vis,
            vis_amp,
            vis_amp_err,
            vis_phi,
            vis_phi_err,
            vis2,
            vis2_err,
            bispectrum,
            t3_phi,
            t3_phi_err,
            t3_amp,
            t3_amp_err,
        });
    }

    /// A frame has closed: it joins the cycle window and its pattern's pool, and waits in
    /// `frames` for [`VisAccumulator::take_frames`] or [`VisAccumulator::finish`].
    fn closed(&mut self, f: FrameVis) {
        self.n_frames += 1;
        // Cycles: four consecutive frames, four distinct patterns, no overlap (a window that
        // does not make a cycle slides by one frame).
        self.window.push((frame_mean(&f), FrameSpan::of(&f)));
        if self.window.len() == 4 {
            let w = &self.window;
            let consecutive = w
                .windows(2)
                .all(|p| p[1].1.first_frame == p[0].1.first_frame + 1);
            let distinct =
                (0..4).all(|a| (a + 1..4).all(|b| !same_pattern(&w[a].0.phase, &w[b].0.phase)));
            if consecutive && distinct {
                let span = w[1..].iter().fold(w[0].1, |s, (_, next)| s.then(*next));
                let means: Vec<PatternMean> = self.window.drain(..).map(|(m, _)| m).collect();
                let cycle = self.debias(&means, span);
                self.cycles.push(cycle);
                self.n_cycles += 1;
            } else {
                self.window.remove(0);
            }
        }
        // Exposure: per pattern over all its frames.
        match self
            .pools
            .iter_mut()
            .find(|p| same_pattern(&p.phase, &f.modulation_phase))
        {
            Some(p) => p.add(&f),
            None => self.pools.push(PatternPool::new(&f)),
        }
        let span = FrameSpan::of(&f);
        self.exposure_span = Some(self.exposure_span.map_or(span, |s| s.then(span)));
        self.frames.push(f);
    }

    /// The frames closed since the last call, in order: a caller that writes them out as they
    /// come (replay spills them to disk) keeps the accumulator's memory independent of the
    /// exposure's length. They are then absent from [`VisResult::frames`].
    pub fn take_frames(&mut self) -> Vec<FrameVis> {
        std::mem::take(&mut self.frames)
    }

    /// The cycles debiased since the last call, in order, as [`VisAccumulator::take_frames`]
    /// for the frames: they are then absent from [`VisResult::cycles`].
    pub fn take_cycles(&mut self) -> Vec<DebiasedVis> {
        std::mem::take(&mut self.cycles)
    }

    /// Closes the current science frame, the last cycle and the exposure.
    pub fn finish(mut self) -> VisResult {
        self.close_frame();
        let frames = std::mem::take(&mut self.frames);
        let mut notes = std::mem::take(&mut self.notes);
        let cycles = std::mem::take(&mut self.cycles);
        let complete = self.n_frames / 4;
        if self.n_cycles < complete {
            notes.push(format!(
                "{} complete cycles of four patterns among {} frames (gaps, skipped frames or repeated patterns break cycles)",
                self.n_cycles,
                self.n_frames
            ));
        }
        let (exposure, exposure_note) = match (self.pools.len(), self.exposure_span) {
            (4, Some(span)) => {
                let means: Vec<PatternMean> = self.pools.iter().map(PatternPool::mean).collect();
                (Some(self.debias(&means, span)), None)
            }
            (0, _) | (_, None) => (None, Some("no valid DIT in the exposure".to_string())),
            (n, _) if n < 4 => (
                None,
                Some(format!(
                    "only {n} of the four modulation patterns are present (phases per baseline: {:?}): an additive bias cannot be cancelled",
                    self.pools.iter().map(|p| p.phase).collect::<Vec<_>>()
                )),
            ),
            (n, _) => (
                None,
                Some(format!(
                    "{n} distinct modulation patterns where the debiasing expects four"
                )),
            ),
        };
        VisResult {
            nwave: self.nwave,
            npol: self.npol,
            frames,
            cycles,
            exposure,
            exposure_note,
            notes,
            n_skipped: self.n_skipped as usize,
            n_bad_length: self.n_bad_length as usize,
        }
    }

    /// Equal-weight de-rotated mean of pattern means (`span`: the frames they come from).
    fn debias(&self, means: &[PatternMean], span: FrameSpan) -> DebiasedVis {
        let nk = self.nk();
        let m = means.len() as f64;
        let mut gamma = vec![Complex64::new(0.0, 0.0); N_BASE * nk];
        let mut gvar = vec![0.0; N_BASE * nk];
        let mut leak = vec![Complex64::new(0.0, 0.0); N_BASE * nk];
        let mut norm = vec![0.0; N_BASE * nk];
        let mut ff = vec![0.0; N_BASE * nk];
        let mut flux = vec![0.0; N_TEL * nk];
        let mut fvar = vec![0.0; N_TEL * nk];
        for p in means {
            for b in 0..N_BASE {
                for k in 0..nk {
                    let i = b * nk + k;
                    let rot = Complex64::from_polar(1.0, -p.phase[b] * self.scale[k % self.nwave]);
                    gamma[i] += rot * p.gamma[i] / m;
                    leak[i] += rot / m;
                    gvar[i] += p.gamma_var_mean[i] / (m * m);
                    norm[i] += p.norm[i] / m;
                    ff[i] += p.ff[i] / m;
                }
            }
            for i in 0..N_TEL * nk {
                flux[i] += p.flux[i] / m;
                fvar[i] += p.flux_var_mean[i] / (m * m);
            }
        }
        let mut vis = Vec::with_capacity(N_BASE * nk);
        let (mut vis_amp, mut vis_amp_err, mut vis_phi, mut vis_phi_err) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut vis2, mut vis2_err) = (Vec::new(), Vec::new());
        for i in 0..N_BASE * nk {
            let v = gamma[i] / norm[i];
            let s1 = (gvar[i] / 2.0).sqrt();
            let g = gamma[i].norm();
            vis.push(v);
            vis_amp.push(v.norm());
            vis_amp_err.push(s1 / norm[i].abs());
            vis_phi.push(v.arg());
            vis_phi_err.push(s1 / g);
            vis2.push(gamma[i].norm_sqr() / ff[i]);
            vis2_err.push(2.0 * g * s1 / ff[i].abs());
        }
        let (mut t3_phi, mut t3_phi_err, mut t3_amp, mut t3_amp_err) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &[ij, jk, ik] in TRIANGLE_BASELINES.iter() {
            for k in 0..nk {
                let (a, b, c) = (ij * nk + k, jk * nk + k, ik * nk + k);
                let t3 = vis[a] * vis[b] * vis[c].conj();
                t3_phi.push(t3.arg());
                t3_phi_err.push(
                    (vis_phi_err[a].powi(2) + vis_phi_err[b].powi(2) + vis_phi_err[c].powi(2))
                        .sqrt(),
                );
                let amp = t3.norm();
                t3_amp.push(amp);
                t3_amp_err.push(
                    amp * ((vis_amp_err[a] / vis_amp[a]).powi(2)
                        + (vis_amp_err[b] / vis_amp[b]).powi(2)
                        + (vis_amp_err[c] / vis_amp[c]).powi(2))
                    .sqrt(),
                );
            }
        }
        DebiasedVis {
            first_frame: span.first_frame,
            last_frame: span.last_frame,
            n_frames: span.n_frames,
            n_dit: span.n_dit,
            time_s: 0.5 * (span.t0 + span.t1),
            int_time_s: span.int_time_s,
            pattern_phases: means.iter().map(|p| p.phase).collect(),
            gamma,
            gamma_err: gvar.iter().map(|v| v.sqrt()).collect(),
            norm,
            ff_mean: ff,
            flux,
            flux_err: fvar.iter().map(|v| v.sqrt()).collect(),
            vis,
            vis_amp,
            vis_amp_err,
            vis_phi,
            vis_phi_err,
            vis2,
            vis2_err,
            t3_phi,
            t3_phi_err,
            t3_amp,
            t3_amp_err,
            bias_leak: leak.iter().map(|l| l.norm()).collect(),
        }
    }
}

/// One frame as a pattern mean.
fn frame_mean(f: &FrameVis) -> PatternMean {
    let n = f.n_dit as f64;
    PatternMean {
        phase: f.modulation_phase,
        gamma: f.gamma_mean.clone(),
        gamma_var_mean: f.gamma_var.iter().map(|&v| var_of_mean(v, n)).collect(),
        norm: f.norm.clone(),
        ff: f.ff_mean.clone(),
        flux: f.flux_mean.clone(),
        flux_var_mean: f.flux_var.iter().map(|&v| var_of_mean(v, n)).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::{not_finite, Sums};
    use crate::geometry::{N_BASE, N_TEL, N_TRI};
    use num_complex::Complex64;
    use rand::{Rng, SeedableRng};

    /// The sums of the fixed-length path (6 and 12 channels) are those of the general one, bit
    /// for bit, over DITs with negative fluxes (a signed square root), left-out baselines
    /// (Γ = 0) and values of very different sizes.
    #[test]
    fn fixed_and_any_channel_counts_give_the_same_sums() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for nk in [6, 12] {
            let (mut fixed, mut any) = (Sums::new(nk), Sums::new(nk));
            let mut negative_products = 0;
            for dit in 0..200 {
                let scale = 10f64.powi(rng.random_range(-3..6));
                let gamma: Vec<Complex64> = (0..N_BASE * nk)
                    .map(|i| {
                        if (i + dit) % 17 == 0 {
                            Complex64::new(0.0, 0.0)
                        } else {
                            Complex64::new(
                                scale * rng.random_range(-1.0..1.0),
                                scale * rng.random_range(-1.0..1.0),
                            )
                        }
                    })
                    .collect();
                let flux: Vec<f64> = (0..N_TEL * nk)
                    .map(|_| scale * rng.random_range(-0.2..1.0))
                    .collect();
                negative_products += flux.iter().filter(|&&f| f < 0.0).count();
                match nk {
                    6 => fixed.add_fixed::<6>(&gamma, &flux),
                    _ => fixed.add_fixed::<12>(&gamma, &flux),
                }
                any.add_any(nk, &gamma, &flux);
            }
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let cbits = |v: &[Complex64]| {
                v.iter()
                    .flat_map(|c| [c.re.to_bits(), c.im.to_bits()])
                    .collect::<Vec<_>>()
            };
            assert_eq!(fixed.n, any.n);
            assert_eq!(cbits(&fixed.gamma), cbits(&any.gamma), "Σ Γ, {nk} channels");
            assert_eq!(bits(&fixed.gamma2), bits(&any.gamma2), "Σ |Γ|²");
            assert_eq!(bits(&fixed.flux), bits(&any.flux), "Σ F");
            assert_eq!(bits(&fixed.flux2), bits(&any.flux2), "Σ F²");
            assert_eq!(bits(&fixed.ff), bits(&any.ff), "Σ FᵢFⱼ");
            assert_eq!(bits(&fixed.sqff), bits(&any.sqff), "Σ √(FᵢFⱼ)");
            assert_eq!(cbits(&fixed.bis), cbits(&any.bis), "Σ B");
            assert_eq!(bits(&fixed.bis2), bits(&any.bis2), "Σ |B|²");
            assert_eq!(fixed.left_out, any.left_out);
            assert_eq!(fixed.bis.len(), N_TRI * nk);
            assert!(negative_products > 0, "negative fluxes were tested");
            assert!(
                fixed.left_out.iter().any(|&x| x > 0),
                "a left-out Γ was tested"
            );
        }
    }

    /// The bit test is `!is_finite` on every class of double: zeros, subnormals, normals, the
    /// largest finite values, both infinities and NaNs of either sign and any payload.
    #[test]
    fn not_finite_is_the_negation_of_is_finite() {
        let values = [
            0.0,
            -0.0,
            f64::MIN_POSITIVE / 3.0,
            -f64::MIN_POSITIVE,
            1.0,
            -2.5e-300,
            f64::MAX,
            f64::MIN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            -f64::NAN,
            f64::from_bits(0x7ff0_0000_0000_0001),
            f64::from_bits(0xfff8_dead_beef_0000),
        ];
        for x in values {
            assert_eq!(not_finite(x), !x.is_finite(), "{x:e} ({:#x})", x.to_bits());
        }
    }
}
