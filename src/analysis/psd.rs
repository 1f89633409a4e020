//! Power spectral densities of phase and OPD series (DESIGN.md §5 "PSD", Fig. "fig:PSDgc").
//!
//! - [`welch`] / [`Welch`]: Welch's averaged periodogram with exactly the conventions of
//!   `scipy.signal.welch(x, fs, window='hann', nperseg, noverlap=nperseg//2, detrend='constant',
//!   scaling='density', return_onesided=True, average='mean')`: periodic Hann window (scipy's
//!   `get_window('hann', nperseg)`, `w_j = ½ − ½ cos(2πj/nperseg)`), segments starting every
//!   `nperseg − nperseg/2` samples, as many as fit (`(n − noverlap) / step`, no padding, trailing
//!   samples dropped), each segment's mean removed before windowing, `|FFT|² / (fs Σ w²)`, doubled
//!   at every frequency except DC and (for even `nperseg`) Nyquist, averaged with equal weights.
//!   Frequencies `k fs / nperseg`, `k = 0..=nperseg/2`. Units: the series' unit squared per Hz
//!   (µm²/Hz for OPD in µm).
//! - [`WelchStream`]: the same estimate while the series streams in, in `O(nperseg)` memory
//!   (`replay` over a 300 s exposure, DESIGN.md §8 "Memory"); segments holding a non-finite sample
//!   are skipped and counted.
//! - [`rejection`] and [`cutoff_3db`]: the rejection transfer (residual PSD / POL PSD) and its
//!   −3 dB cut-off (DESIGN.md §5 "PSD", §8 GD-loop cut-off).
//! - [`Psd::reverse_cumulative_rms`]: `sqrt(∫_f^{f_max} PSD df)`, the curve of Fig. "fig:PSDgc".
//! - [`Psd::fit_power_law`]: `PSD ≈ A f^α` over a band, least squares in log-log (the paper
//!   measures `≈ 1·f⁻²` µm²/Hz below 10 Hz).
//!
//! The FFT is `rustfft`'s, planned once per segment length and reused for every segment (and, with
//! a [`Welch`] value, for every series of that length).

use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;
use wide::f64x2;

/// A one-sided power spectral density.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Psd {
    /// Frequencies (Hz), increasing from 0.
    pub frequency_hz: Vec<f64>,
    /// One-sided density at each frequency (unit² / Hz).
    pub density: Vec<f64>,
}

/// Why a PSD or a quantity derived from it cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PsdError {
    /// Sampling rate not finite and positive.
    #[error("sampling rate must be finite and > 0 (got {0})")]
    InvalidRate(f64),
    /// Segment length below 2 (a 1-point Hann window is 0).
    #[error("segment length must be at least 2 (got {0})")]
    InvalidSegment(usize),
    /// Series shorter than the segment length (a [`Welch`] value has a fixed segment length;
    /// [`welch`] shortens the segment instead, as scipy does).
    #[error("series of {n} samples is shorter than the segment length {nperseg}")]
    TooShort {
        /// Samples given.
        n: usize,
        /// Segment length.
        nperseg: usize,
    },
    /// A NaN or infinite sample.
    #[error("non-finite sample at index {index}")]
    NonFinite {
        /// Index of the first non-finite sample.
        index: usize,
    },
    /// Fewer than two usable points (f > 0, density > 0, distinct frequencies) in the band.
    #[error("power-law fit needs at least two distinct positive-frequency points with positive density in [{f_min}, {f_max}] Hz (found {found})")]
    NotEnoughPoints {
        /// Band start (Hz).
        f_min: f64,
        /// Band end (Hz).
        f_max: f64,
        /// Usable points found.
        found: usize,
    },
}

/// Quadrature rule of [`Psd::reverse_cumulative_rms`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Integration {
    /// Trapezoids between consecutive bins: the integral `∫_{f_k}^{f_max}` of the piecewise-linear
    /// PSD; 0 at the last bin.
    #[default]
    Trapezoid,
    /// Each bin `j ≥ k` counts `PSD_j Δf`: at DC this is the total power the Welch estimate
    /// represents (Parseval; the variance of the series for white noise); `PSD_last Δf` at the last
    /// bin.
    Rectangle,
}

/// A power law `PSD ≈ amplitude · f^exponent`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PowerLaw {
    /// `A`, the density at 1 Hz (unit²/Hz).
    pub amplitude: f64,
    /// `α`.
    pub exponent: f64,
    /// Number of bins used.
    pub n_points: usize,
    /// RMS of the log-log residuals `ln PSD − ln(A f^α)` (natural log).
    pub rms_log_residual: f64,
}

/// A reusable Welch estimator for one sampling rate and segment length: the window, the FFT plan
/// and its buffers are built once.
pub struct Welch {
    fs: f64,
    nperseg: usize,
    window: Vec<f64>,
    scale: f64,
    fft: Arc<dyn Fft<f64>>,
    buf: Vec<Complex<f64>>,
    scratch: Vec<Complex<f64>>,
}

impl std::fmt::Debug for Welch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Welch")
            .field("fs", &self.fs)
            .field("nperseg", &self.nperseg)
            .finish_non_exhaustive()
    }
}

/// scipy's `get_window('hann', n)` (periodic): `½ − ½ cos(2πj/n)`.
pub fn hann_periodic(n: usize) -> Vec<f64> {
    (0..n)
        .map(|j| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * j as f64 / n as f64).cos())
        .collect()
}

impl Welch {
    /// An estimator for sampling rate `fs` (Hz) and segment length `nperseg` (overlap
    /// `nperseg / 2`).
    ///
    /// # Errors
    /// [`PsdError::InvalidRate`], [`PsdError::InvalidSegment`] (`nperseg < 2`).
    pub fn new(fs: f64, nperseg: usize) -> Result<Self, PsdError> {
        if !(fs.is_finite() && fs > 0.0) {
            return Err(PsdError::InvalidRate(fs));
        }
        if nperseg < 2 {
            return Err(PsdError::InvalidSegment(nperseg));
        }
        let window = hann_periodic(nperseg);
        let s2: f64 = window.iter().map(|w| w * w).sum();
        let scale = 1.0 / (fs * s2);
        let fft = FftPlanner::new().plan_fft_forward(nperseg);
        let scratch = vec![Complex::new(0.0, 0.0); fft.get_inplace_scratch_len()];
        Ok(Self {
            fs,
            nperseg,
            window,
            scale,
            fft,
            buf: vec![Complex::new(0.0, 0.0); nperseg],
            scratch,
        })
    }

    /// Segment length.
    pub fn nperseg(&self) -> usize {
        self.nperseg
    }

    /// Sampling rate (Hz).
    pub fn fs(&self) -> f64 {
        self.fs
    }

    /// The frequencies of the estimate, `k · (1 / (nperseg / fs))` as numpy's `rfftfreq`.
    pub fn frequencies(&self) -> Vec<f64> {
        let val = 1.0 / (self.nperseg as f64 * (1.0 / self.fs));
        (0..=self.nperseg / 2).map(|k| k as f64 * val).collect()
    }

    /// The Welch PSD of `x`.
    ///
    /// # Errors
    /// [`PsdError::TooShort`] when `x.len() < nperseg`, [`PsdError::NonFinite`].
    pub fn psd(&mut self, x: &[f64]) -> Result<Psd, PsdError> {
        let n = x.len();
        let nperseg = self.nperseg;
        if n < nperseg {
            return Err(PsdError::TooShort { n, nperseg });
        }
        if let Some(index) = x.iter().position(|v| !v.is_finite()) {
            return Err(PsdError::NonFinite { index });
        }
        let noverlap = nperseg / 2;
        let step = nperseg - noverlap;
        let nseg = (n - noverlap) / step;
        let mut acc = vec![0.0; nperseg / 2 + 1];
        for s in 0..nseg {
            self.accumulate_segment(&x[s * step..s * step + nperseg], &mut acc);
        }
        Ok(self.density_from(&acc, nseg))
    }

    /// Adds `|FFT(w · (seg − mean seg))|²` of one segment of `nperseg` samples to `acc`
    /// (`nperseg / 2 + 1` bins).
    fn accumulate_segment(&mut self, seg: &[f64], acc: &mut [f64]) {
        let nperseg = self.nperseg;
        let mean = seg.iter().sum::<f64>() / nperseg as f64;
        for ((b, &v), &w) in self.buf.iter_mut().zip(seg).zip(&self.window) {
            *b = Complex::new(w * (v - mean), 0.0);
        }
        self.fft
            .process_with_scratch(&mut self.buf, &mut self.scratch);
        for (a, c) in acc.iter_mut().zip(&self.buf) {
            *a += c.norm_sqr();
        }
    }

    /// Adds the periodograms of two segments at once, as two calls of
    /// [`accumulate_segment`](Self::accumulate_segment) would, with one complex FFT: `z = a + i·b`
    /// (each windowed, mean removed), and since both are real, `A_k = (Z_k + Z*_{N−k})/2` and
    /// `B_k = (Z_k − Z*_{N−k})/(2i)`. Rounding: the FFT's errors scale with the energy of both
    /// series, so each spectrum gets an absolute error of order `1e-16·log₂N·‖a + ib‖` per bin
    /// instead of `‖b‖`: measured on replays at most 1.7e-13 relative, far below the 1e-9 to
    /// which the densities are checked against scipy. A constant segment would get this
    /// rounding noise instead of exact zeros, so [`WelchPair`] transforms such a pair apart.
    fn accumulate_pair(&mut self, a: &[f64], b: &[f64], acc_a: &mut [f64], acc_b: &mut [f64]) {
        let n = self.nperseg;
        let mean_a = a.iter().sum::<f64>() / n as f64;
        let mean_b = b.iter().sum::<f64>() / n as f64;
        for (((z, &x), &y), &w) in self.buf.iter_mut().zip(a).zip(b).zip(&self.window) {
            *z = Complex::new(w * (x - mean_a), w * (y - mean_b));
        }
        self.fft
            .process_with_scratch(&mut self.buf, &mut self.scratch);
        // Bin k pairs Z_k with Z_{N−k}: bin 0 with itself (N − 0 ≡ 0), the others with
        // `z[n − k]`, indexed directly rather than as `(n − k) % n` (a division per bin).
        let z = &self.buf[..n];
        let bin = |pa: &mut f64, pb: &mut f64, z: Complex<f64>, zc: Complex<f64>| {
            let zc = zc.conj();
            *pa += 0.25 * (z + zc).norm_sqr();
            *pb += 0.25 * (z - zc).norm_sqr();
        };
        let nfreq = acc_a.len().min(acc_b.len()).min(n);
        if nfreq == 0 {
            return;
        }
        bin(&mut acc_a[0], &mut acc_b[0], z[0], z[0]);
        // Bins 1, 2, … two at a time (`f64x2` lanes: bins k and k + 1 against N − k and
        // N − k − 1), the same operations as `bin` in the same order, so the same bits.
        let quarter = f64x2::splat(0.25);
        let mut k = 1;
        while k + 1 < nfreq {
            let (z0, z1, m0, m1) = (z[k], z[k + 1], z[n - k], z[n - k - 1]);
            let (zr, zi) = (f64x2::new([z0.re, z1.re]), f64x2::new([z0.im, z1.im]));
            // conj(Z_{N−k}): (mᵣ, −mᵢ).
            let (mr, mi) = (f64x2::new([m0.re, m1.re]), -f64x2::new([m0.im, m1.im]));
            let (sr, si) = (zr + mr, zi + mi);
            let (dr, di) = (zr - mr, zi - mi);
            let pa = f64x2::new([acc_a[k], acc_a[k + 1]]) + quarter * (sr * sr + si * si);
            let pb = f64x2::new([acc_b[k], acc_b[k + 1]]) + quarter * (dr * dr + di * di);
            [acc_a[k], acc_a[k + 1]] = pa.to_array();
            [acc_b[k], acc_b[k + 1]] = pb.to_array();
            k += 2;
        }
        if k < nfreq {
            bin(&mut acc_a[k], &mut acc_b[k], z[k], z[n - k]);
        }
    }

    /// The one-sided density from the accumulated periodograms of `nseg ≥ 1` segments.
    fn density_from(&self, acc: &[f64], nseg: usize) -> Psd {
        let nfreq = self.nperseg / 2 + 1;
        // One-sided doubling: every bin except DC and, for even nperseg, Nyquist.
        let last_doubled = if self.nperseg.is_multiple_of(2) {
            nfreq - 1
        } else {
            nfreq
        };
        let density = acc
            .iter()
            .enumerate()
            .map(|(k, &a)| {
                let one = a * self.scale;
                let one = if k >= 1 && k < last_doubled {
                    2.0 * one
                } else {
                    one
                };
                one / nseg as f64
            })
            .collect();
        Psd {
            frequency_hz: self.frequencies(),
            density,
        }
    }
}

/// The Welch PSD of `x` sampled at `fs` Hz with segments of `nperseg` samples, 50 % overlap,
/// periodic Hann window, per-segment mean removal, one-sided density: the numbers of
/// `scipy.signal.welch(x, fs, window='hann', nperseg=nperseg)` (module documentation).
///
/// As scipy does, a segment longer than the series is shortened to the series' length (scipy
/// warns; the caller can compare [`Psd::frequency_hz`]'s length with `nperseg / 2 + 1`).
/// DESIGN.md §10 uses `nperseg = min(4096, N)`.
///
/// # Errors
/// [`PsdError::InvalidRate`], [`PsdError::InvalidSegment`] (`nperseg` < 2 or a series shorter than
/// 2), [`PsdError::NonFinite`].
pub fn welch(x: &[f64], fs: f64, nperseg: usize) -> Result<Psd, PsdError> {
    let nperseg = if nperseg > x.len() { x.len() } else { nperseg };
    Welch::new(fs, nperseg)?.psd(x)
}

/// Welch's estimate computed while the series streams in, in `O(nperseg)` memory: the numbers of
/// [`welch`] over the same samples (the same segments, in the same order, through the same
/// arithmetic), without keeping the series.
///
/// Samples are kept only until the segment that needs them is complete: a buffer of `nperseg`
/// samples; when it is full the segment is transformed and accumulated and the first
/// `nperseg − nperseg/2` samples are dropped (50 % overlap).
///
/// Non-finite samples (NaN, ±∞: a POL that is unavailable, a residual of an untracked DIT) never
/// panic and never poison the estimate: **every segment containing one is skipped** (not
/// accumulated) and counted in [`WelchStream::skipped_segments`]; the average is over the
/// segments kept ([`WelchStream::segments`]). Without non-finite samples the result equals
/// [`welch`]'s. A series shorter than `nperseg` (the whole series is then still in the buffer) is
/// estimated as [`welch`] does: with the segment shortened to the series' length.
pub struct WelchStream {
    welch: Welch,
    /// The estimator of the last series shorter than `nperseg` (its segment is the series'
    /// length), kept for the next one of the same length: replay estimates one per science
    /// frame and baseline, and planning an FFT of such a length each time cost more than the
    /// transform.
    short: Option<Welch>,
    /// The samples of the segment in progress (at most `nperseg`).
    buf: Vec<f64>,
    /// Accumulated periodograms (`nperseg / 2 + 1` bins).
    acc: Vec<f64>,
    /// Samples pushed.
    n: usize,
    /// Index (in the pushed series) of the first sample held in `buf`.
    buf_start: usize,
    /// Index of the last non-finite sample pushed.
    last_bad: Option<usize>,
    /// Non-finite samples pushed.
    n_bad: usize,
    /// Segments accumulated.
    kept: usize,
    /// Segments skipped for holding a non-finite sample.
    skipped: usize,
}

impl std::fmt::Debug for WelchStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WelchStream")
            .field("fs", &self.welch.fs)
            .field("nperseg", &self.welch.nperseg)
            .field("samples", &self.n)
            .field("segments", &self.kept)
            .field("skipped_segments", &self.skipped)
            .finish_non_exhaustive()
    }
}

impl WelchStream {
    /// A streaming estimator for sampling rate `fs` (Hz) and segment length `nperseg` (overlap
    /// `nperseg / 2`).
    ///
    /// # Errors
    /// [`PsdError::InvalidRate`], [`PsdError::InvalidSegment`] (`nperseg < 2`).
    pub fn new(fs: f64, nperseg: usize) -> Result<Self, PsdError> {
        let welch = Welch::new(fs, nperseg)?;
        Ok(Self {
            welch,
            short: None,
            buf: Vec::with_capacity(nperseg),
            acc: vec![0.0; nperseg / 2 + 1],
            n: 0,
            buf_start: 0,
            last_bad: None,
            n_bad: 0,
            kept: 0,
            skipped: 0,
        })
    }

    /// Segment length.
    pub fn nperseg(&self) -> usize {
        self.welch.nperseg
    }

    /// Samples pushed so far.
    pub fn len(&self) -> usize {
        self.n
    }

    /// No sample pushed yet.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Complete segments accumulated so far.
    pub fn segments(&self) -> usize {
        self.kept
    }

    /// Complete segments skipped so far because they hold a non-finite sample.
    pub fn skipped_segments(&self) -> usize {
        self.skipped
    }

    /// The frequencies of the estimate [`WelchStream::finish`] would give now: those of the
    /// segment length, or of the series pushed when it is shorter (none below 2 samples). A
    /// caller that gets [`PsdError::NonFinite`] can still lay out the spectrum it lacks.
    pub fn frequencies(&self) -> Vec<f64> {
        let len = if self.n < self.welch.nperseg {
            self.buf.len()
        } else {
            self.welch.nperseg
        };
        if len < 2 {
            return vec![];
        }
        // As `Welch::frequencies`, bit for bit.
        let val = 1.0 / (len as f64 * (1.0 / self.welch.fs));
        (0..=len / 2).map(|k| k as f64 * val).collect()
    }

    /// Non-finite samples pushed so far.
    pub fn non_finite_samples(&self) -> usize {
        self.n_bad
    }

    /// Appends one sample.
    pub fn push(&mut self, x: f64) {
        if self.append(x) {
            let ok = self.segment_ok();
            if ok {
                self.welch.accumulate_segment(&self.buf, &mut self.acc);
            }
            self.advance(ok);
        }
    }

    /// Appends one sample to the buffer; true when it completes a segment.
    #[inline]
    fn append(&mut self, x: f64) -> bool {
        if !x.is_finite() {
            self.last_bad = Some(self.n);
            self.n_bad += 1;
        }
        self.buf.push(x);
        self.n += 1;
        self.buf.len() == self.welch.nperseg
    }

    /// The complete segment in the buffer holds no non-finite sample.
    fn segment_ok(&self) -> bool {
        self.last_bad.is_none_or(|i| i < self.buf_start)
    }

    /// Counts the complete segment (kept or skipped) and drops the samples no later segment uses.
    fn advance(&mut self, kept: bool) {
        if kept {
            self.kept += 1;
        } else {
            self.skipped += 1;
        }
        let nperseg = self.welch.nperseg;
        let step = nperseg - nperseg / 2;
        self.buf.drain(..step);
        self.buf_start += step;
    }

    /// Appends samples in order.
    pub fn push_slice(&mut self, xs: &[f64]) {
        for &x in xs {
            self.push(x);
        }
    }

    /// The estimate from the samples pushed so far; the estimator is then empty again (same rate
    /// and segment length, FFT plan kept).
    ///
    /// # Errors
    /// As [`WelchStream::finish`].
    pub fn finish_and_reset(&mut self) -> Result<Psd, PsdError> {
        self.finish_and_reset_after(Self::estimate)
    }

    /// `take(self)`, then the stream is emptied (same rate and segment length, plans kept).
    fn finish_and_reset_after<T>(&mut self, take: impl FnOnce(&mut Self) -> T) -> T {
        let out = take(self);
        self.buf.clear();
        self.acc.iter_mut().for_each(|a| *a = 0.0);
        self.n = 0;
        self.buf_start = 0;
        self.last_bad = None;
        self.n_bad = 0;
        self.kept = 0;
        self.skipped = 0;
        out
    }

    /// The estimate: [`welch`]`(series, fs, nperseg)` of the pushed series when every sample is
    /// finite; otherwise the average of the segments without a non-finite sample.
    ///
    /// # Errors
    /// [`PsdError::InvalidSegment`] for fewer than 2 samples (as [`welch`]);
    /// [`PsdError::NonFinite`] (index of the last non-finite sample) when no segment is free of
    /// non-finite samples.
    pub fn finish(mut self) -> Result<Psd, PsdError> {
        self.estimate()
    }

    fn estimate(&mut self) -> Result<Psd, PsdError> {
        let nperseg = self.welch.nperseg;
        if self.n < nperseg {
            // The whole series is in the buffer: shorten the segment to it, as `welch` does.
            if let Some(index) = self.last_bad {
                return Err(PsdError::NonFinite { index });
            }
            let len = self.buf.len();
            if self.short.as_ref().is_none_or(|w| w.nperseg != len) {
                self.short = Some(Welch::new(self.welch.fs, len)?);
            }
            return self.short.as_mut().expect("set above").psd(&self.buf);
        }
        if self.kept == 0 {
            return Err(PsdError::NonFinite {
                index: self.last_bad.unwrap_or(0),
            });
        }
        Ok(self.welch.density_from(&self.acc, self.kept))
    }
}

/// Two series sampled together (the POL and the residual of one baseline), each estimated
/// exactly as a [`WelchStream`] of its own would (same segments, same non-finite rule, same
/// short-series rule), but with one complex FFT for each pair of segments where both are
/// usable (see `Welch::accumulate_pair`): replay transforms twelve series per science frame
/// and for the exposure, and this halves the FFTs.
#[derive(Debug)]
pub struct WelchPair {
    a: WelchStream,
    b: WelchStream,
}

/// Not a constant: a constant segment is transformed on its own, to keep its exact zeros.
fn varies(x: &[f64]) -> bool {
    x.first().is_some_and(|&f| x.iter().any(|&v| v != f))
}

impl WelchPair {
    /// Two streaming estimators (see [`WelchStream::new`]).
    ///
    /// # Errors
    /// As [`WelchStream::new`].
    pub fn new(fs: f64, nperseg: usize) -> Result<Self, PsdError> {
        Ok(Self {
            a: WelchStream::new(fs, nperseg)?,
            b: WelchStream::new(fs, nperseg)?,
        })
    }

    /// Appends one sample of each series.
    #[inline]
    pub fn push(&mut self, xa: f64, xb: f64) {
        let full = self.a.append(xa);
        self.b.append(xb);
        if full {
            self.segment();
        }
    }

    /// The segments just completed: transformed (once in `nperseg / 2` samples, so kept out
    /// of line: inlined, its registers were saved and restored on every sample).
    #[inline(never)]
    fn segment(&mut self) {
        let (ok_a, ok_b) = (self.a.segment_ok(), self.b.segment_ok());
        let WelchStream {
            welch, buf, acc, ..
        } = &mut self.a;
        if ok_a && ok_b && varies(buf) && varies(&self.b.buf) {
            welch.accumulate_pair(buf, &self.b.buf, acc, &mut self.b.acc);
        } else {
            if ok_a {
                welch.accumulate_segment(buf, acc);
            }
            if ok_b {
                self.b
                    .welch
                    .accumulate_segment(&self.b.buf, &mut self.b.acc);
            }
        }
        self.a.advance(ok_a);
        self.b.advance(ok_b);
    }

    /// The two streams, to ask for their segment counts and frequencies.
    pub fn streams(&self) -> (&WelchStream, &WelchStream) {
        (&self.a, &self.b)
    }

    /// The two estimates (as [`WelchStream::finish`] each).
    pub fn finish(mut self) -> (Result<Psd, PsdError>, Result<Psd, PsdError>) {
        self.estimate()
    }

    /// The two estimates, then empty again (as [`WelchStream::finish_and_reset`] each).
    pub fn finish_and_reset(&mut self) -> (Result<Psd, PsdError>, Result<Psd, PsdError>) {
        let out = self.estimate();
        // The estimates are taken: resetting each stream only empties it.
        self.a.finish_and_reset_after(|_| ());
        self.b.finish_and_reset_after(|_| ());
        out
    }

    fn estimate(&mut self) -> (Result<Psd, PsdError>, Result<Psd, PsdError>) {
        let len = self.a.buf.len();
        let short = self.a.n < self.a.welch.nperseg && self.a.n == self.b.n;
        let clean = self.a.last_bad.is_none() && self.b.last_bad.is_none();
        if short && len >= 2 && clean && varies(&self.a.buf) && varies(&self.b.buf) {
            // Both whole series are in the buffers: one segment of their length each.
            let fs = self.a.welch.fs;
            if self.a.short.as_ref().is_none_or(|w| w.nperseg != len) {
                match Welch::new(fs, len) {
                    Ok(w) => self.a.short = Some(w),
                    Err(e) => return (Err(e.clone()), Err(e)),
                }
            }
            let w = self.a.short.as_mut().expect("set above");
            let mut acc_a = vec![0.0; len / 2 + 1];
            let mut acc_b = vec![0.0; len / 2 + 1];
            w.accumulate_pair(&self.a.buf, &self.b.buf, &mut acc_a, &mut acc_b);
            return (Ok(w.density_from(&acc_a, 1)), Ok(w.density_from(&acc_b, 1)));
        }
        (self.a.estimate(), self.b.estimate())
    }
}

/// The rejection transfer `residual PSD / POL PSD` at each frequency (DESIGN.md §5 "PSD"): the
/// power rejection of the loop, `|1 / (1 + L)|²` for a linear loop of open-loop gain `L`.
///
/// Bins are paired by index over the shorter of the two; a bin is NaN where the two frequencies
/// differ (by more than 1e-9 relative: estimates of different rates or segment lengths), where the
/// POL density is not finite and positive, or where the residual density is not finite.
pub fn rejection(residual: &Psd, pol: &Psd) -> Vec<f64> {
    let n = residual
        .density
        .len()
        .min(pol.density.len())
        .min(residual.frequency_hz.len())
        .min(pol.frequency_hz.len());
    (0..n)
        .map(|k| {
            let (fr, fp) = (residual.frequency_hz[k], pol.frequency_hz[k]);
            let (r, p) = (residual.density[k], pol.density[k]);
            let same = (fr - fp).abs() <= 1e-9 * fr.abs().max(fp.abs());
            if same && r.is_finite() && p.is_finite() && p > 0.0 {
                r / p
            } else {
                f64::NAN
            }
        })
        .collect()
}

/// The −3 dB cut-off of a power rejection curve: the frequency where the rejection first reaches
/// ½ going up in frequency.
///
/// Definition: over the bins with `f > 0` and a finite rejection, in increasing frequency, the first
/// bin `k` with `rejection ≥ ½` whose previous usable bin `j` has `rejection < ½`; the cut-off is
/// interpolated linearly in `ln f` between them,
/// `ln f_c = ln f_j + (½ − r_j)/(r_k − r_j) · (ln f_k − ln f_j)`. `None` when the rejection never
/// reaches ½, or already is ≥ ½ at the lowest usable bin (the cut-off is below the resolution),
/// or the two slices are empty.
///
/// Interpolation error: for a rejection `r(x)` smooth in `x = ln f`, the error in `ln f_c` is at
/// most `(Δx²/8)·max|r''| / min r'` over the bracketing interval (`Δx = ln(f_k/f_j)`). For a
/// first-order high-pass `r = f²/(f² + f_c²)` (a logistic in `x` with its inflection at `f_c`)
/// `r'' = 2r'(1 − 2r)` vanishes at the crossing and `|1 − 2r| ≤ Δx` within the bracket, so the
/// relative error on `f_c` is about `Δx³/4` at most: ≈ 1e-6 on a 0.22 Hz grid around 13 Hz.
pub fn cutoff_3db(frequency_hz: &[f64], rejection: &[f64]) -> Option<f64> {
    let mut prev: Option<(f64, f64)> = None;
    for (&f, &r) in frequency_hz.iter().zip(rejection) {
        if !(f > 0.0 && f.is_finite() && r.is_finite()) {
            continue;
        }
        if r >= 0.5 {
            let (fj, rj) = prev?;
            let (xj, xk) = (fj.ln(), f.ln());
            let t = (0.5 - rj) / (r - rj);
            return Some((xj + t * (xk - xj)).exp());
        }
        prev = Some((f, r));
    }
    None
}

impl Psd {
    /// Frequency resolution of a uniform grid (`f_1 − f_0`), 0 with fewer than two bins.
    pub fn resolution_hz(&self) -> f64 {
        if self.frequency_hz.len() < 2 {
            0.0
        } else {
            self.frequency_hz[1] - self.frequency_hz[0]
        }
    }

    /// Reverse cumulative RMS `c_k = sqrt(∫_{f_k}^{f_max} PSD df)` at every bin (Fig.
    /// "fig:PSDgc"), in the series' unit, with the quadrature `rule` ([`Integration`]; trapezoid by
    /// default). Works on non-uniform grids (rectangle width `f_{j+1} − f_j`, the last bin taking
    /// the previous width).
    pub fn reverse_cumulative_rms(&self, rule: Integration) -> Vec<f64> {
        let f = &self.frequency_hz;
        let p = &self.density;
        let k = f.len().min(p.len());
        let mut out = vec![0.0; k];
        if k == 0 {
            return out;
        }
        let mut tail = 0.0;
        match rule {
            Integration::Trapezoid => {
                for j in (0..k - 1).rev() {
                    tail += 0.5 * (p[j] + p[j + 1]) * (f[j + 1] - f[j]);
                    out[j] = tail.max(0.0).sqrt();
                }
            }
            Integration::Rectangle => {
                for j in (0..k).rev() {
                    let df = if j + 1 < k {
                        f[j + 1] - f[j]
                    } else if k >= 2 {
                        f[k - 1] - f[k - 2]
                    } else {
                        0.0
                    };
                    tail += p[j] * df;
                    out[j] = tail.max(0.0).sqrt();
                }
            }
        }
        out
    }

    /// Fits `PSD ≈ A f^α` to the bins with `f_min ≤ f ≤ f_max`, `f > 0` and a positive finite
    /// density, by unweighted least squares of `ln PSD = ln A + α ln f`.
    ///
    /// Every bin counts once, so on Welch's linear grid the upper part of a band weighs more than
    /// its lower decades. The log of an averaged periodogram is biased low by a constant (≈ −1/K
    /// for K independent segments), which lowers `A` slightly and leaves `α` unchanged.
    ///
    /// # Errors
    /// [`PsdError::NotEnoughPoints`] when fewer than two usable bins with distinct frequencies lie
    /// in the band.
    pub fn fit_power_law(&self, f_min: f64, f_max: f64) -> Result<PowerLaw, PsdError> {
        let pts: Vec<(f64, f64)> = self
            .frequency_hz
            .iter()
            .zip(&self.density)
            .filter(|(&f, &p)| f > 0.0 && f >= f_min && f <= f_max && p > 0.0 && p.is_finite())
            .map(|(&f, &p)| (f.ln(), p.ln()))
            .collect();
        let not_enough = PsdError::NotEnoughPoints {
            f_min,
            f_max,
            found: pts.len(),
        };
        if pts.len() < 2 {
            return Err(not_enough);
        }
        let m = pts.len() as f64;
        let mx = pts.iter().map(|p| p.0).sum::<f64>() / m;
        let my = pts.iter().map(|p| p.1).sum::<f64>() / m;
        let sxx: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
        let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
        if sxx <= 0.0 {
            return Err(not_enough);
        }
        let exponent = sxy / sxx;
        let ln_a = my - exponent * mx;
        let ss: f64 = pts
            .iter()
            .map(|p| {
                let r = p.1 - (ln_a + exponent * p.0);
                r * r
            })
            .sum();
        Ok(PowerLaw {
            amplitude: ln_a.exp(),
            exponent,
            n_points: pts.len(),
            rms_log_residual: (ss / m).sqrt(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::Welch;

    /// The pair accumulation in lanes adds, bin by bin, what the scalar formula
    /// `¼|Z_k + Z*_{N−k}|²`, `¼|Z_k − Z*_{N−k}|²` adds, bit for bit, for even and odd segment
    /// lengths (a science frame's 227 among them) and the shortest ones, where the bins are too
    /// few for a pair of lanes.
    #[test]
    fn pair_accumulation_in_lanes_is_the_scalar_formula() {
        for n in [2, 3, 4, 5, 16, 17, 227, 256] {
            let mut w = Welch::new(909.0, n).unwrap();
            let a: Vec<f64> = (0..n)
                .map(|j| (0.37 * j as f64).sin() + 1e-3 * j as f64)
                .collect();
            let b: Vec<f64> = (0..n).map(|j| (1.3 * j as f64).cos() * 2.5).collect();
            let nfreq = n / 2 + 1;
            // Start from non-zero sums, as after earlier segments.
            let start: Vec<f64> = (0..nfreq).map(|k| 0.1 * k as f64).collect();
            let (mut acc_a, mut acc_b) = (start.clone(), start.clone());
            w.accumulate_pair(&a, &b, &mut acc_a, &mut acc_b);
            // The transform `accumulate_pair` took, from its buffer, and the scalar formula.
            let z = w.buf.clone();
            let (mut want_a, mut want_b) = (start.clone(), start);
            for k in 0..nfreq {
                let zc = z[(n - k) % n].conj();
                want_a[k] += 0.25 * (z[k] + zc).norm_sqr();
                want_b[k] += 0.25 * (z[k] - zc).norm_sqr();
            }
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&acc_a), bits(&want_a), "nperseg {n}, first series");
            assert_eq!(bits(&acc_b), bits(&want_b), "nperseg {n}, second series");
        }
    }
}
