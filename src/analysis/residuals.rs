//! Residual tables of `replay` per baseline and per window, in bounded memory (DESIGN.md §5
//! "Residual tables", §8 last bullet, §10 "Analysis").
//!
//! `replay` pushes one [`DitSample`] per DIT (the core's pseudo-open-loop OPD, wrapped residual,
//! S/N, Var Φ of Eq. "eq:varPhi", tracking and loss flags, GD 2π jumps) into a
//! [`ResidualAccumulator`]; [`ResidualAccumulator::finish`] gives one [`ResidualRow`] per (window,
//! baseline). Nothing grows with the exposure except the rows themselves (which
//! [`ResidualAccumulator::drain_rows`] hands out as frames complete): running sums, a streaming
//! Welch estimate of the POL and the residual together ([`WelchPair`]) and a fixed log-spaced
//! histogram ([`LogHistogram`]) for the medians, per baseline, for the current science frame
//! and for the exposure. The sums and counts of the six baselines are kept two to a vector
//! ([`crate::lanes`]), bit for bit the scalar arithmetic.
//!
//! Definitions (the numbers the rows hold):
//! - **Windows** (DESIGN.md §10): the science frames, then the whole exposure. `replay` gives
//!   each DIT its frame ([`ResidualAccumulator::push_in_frame`]: the runs of one recorded `STEPS`
//!   pattern, [`crate::analysis::set_point`]), and the row spans the frame's first DIT to its
//!   last plus one DIT; [`ResidualAccumulator::push`] applies the DIT rule instead: frame `k`
//!   holds the DITs with time (s since the acquisition start) in `[k, k+1)·DIT₂`, `DIT₂` =
//!   `ESO DET2 SEQ1 DIT` (0.5 s when absent), a DIT with a non-finite or negative time counting
//!   for the exposure only. A science frame with fewer than [`MIN_FRAME_DITS`] (8) DITs gets no
//!   row of its own: its DITs are *merged into the whole exposure* (they always count there).
//!   DITs are expected in order: a DIT of another frame closes the current one. Each row says
//!   which set point its DITs' residuals used (`STEPS`, `DIT rule` or `mixed`) and counts the
//!   POL's order corrections in it.
//! - **Tracked DITs**: the residual statistics (RMS, noise, median S/N, fringe jumps) use only the
//!   DITs where the baseline is tracked (state TRACKING and weight > 0); untracked DITs would mix
//!   the search sweep into the RMS. `tracking_ratio` = tracked DITs / DITs of the window. The POL
//!   statistics use every DIT with a finite POL (the atmosphere does not depend on tracking).
//! - **RMS** about the window mean, `sqrt(⟨(x − x̄)²⟩)` (population variance), in nm.
//! - **Measurement noise** (DESIGN.md §8): `σ_n² = (λ0/2π)²·⟨Var Φ⟩` µm² over the tracked DITs
//!   with a finite Var Φ (`noise_nm = σ_n`); the noise-subtracted RMS is
//!   `sqrt(max(rms² − σ_n², 0))` (NaN when no Var Φ is finite). Truth residuals of the simulator
//!   (noise-free) compare with the noise-subtracted figure (DESIGN.md §10).
//! - **Contrast loss** `exp(−σ²/2)` with `σ = 2π·rms_noise_subtracted/λ0` (rad at λ0).
//! - **Fringe jumps**: DITs with a GD-controller 2π jump on the baseline while it is tracked. On
//!   real data there is no truth to see a sustained 2π step of the residual against; the GD
//!   controller's 2π correction (against R·Ψ) is how a fringe jump shows (DESIGN.md §10).
//! - **Drop-outs**: flux drop-out events, counted on the transition of "a telescope of the
//!   baseline is lost" from false to true (a second telescope going lost while the first still is
//!   adds none; a telescope already lost at the first DIT is no event); counted on every DIT,
//!   tracked or not.
//! - **Median S/N** over the tracked DITs with a finite S/N, by a [`LogHistogram`] (relative
//!   accuracy [`LogHistogram::RELATIVE_ACCURACY`] ≈ 1.2e-3), for frames as for the exposure.
//! - **POL PSD power law** `A f^α` below 10 Hz ([`Psd::fit_power_law`] over `0 < f ≤ 10` Hz; the
//!   paper's `1·f⁻²` µm²/Hz) and the **−3 dB cut-off** of the rejection residual PSD / POL PSD
//!   ([`rejection`], [`cutoff_3db`]), from streaming Welch estimates (DESIGN.md §5 "PSD"):
//!   `nperseg = min(4096, N)` with N the exposure's DIT count from the hint (4096 when the hint is
//!   below 2) for the exposure, `min(4096, round(DIT₂·rate))` for a frame (a frame's samples
//!   only). The residual series given to Welch is the residual on tracked DITs and NaN elsewhere,
//!   so Welch segments holding an untracked DIT (or an unavailable POL) are skipped
//!   ([`WelchPair`], as [`crate::analysis::psd::WelchStream`] does). Each window's spectra start
//!   at its first DIT with a finite POL (the exposure's first DITs have none while the piezo
//!   history fills up), the segment shortened to what remains when fewer. `pol_psd_slope`/`pol_psd_amplitude` are NaN when fewer than 3 bins with a
//!   positive density fall in `0 < f ≤ 10` Hz; the cut-off is NaN when not computable.

use crate::analysis::psd::{cutoff_3db, rejection, Psd, WelchPair};
use crate::analysis::set_point::SetPointSource;
use crate::geometry::{BASELINES, BASELINE_NAMES};
use crate::lanes::{add_where, count_where, finite, load, mask};
use wide::f64x2;

const NB: usize = 6;

/// Science frames with fewer DITs than this get no row: they are merged into the exposure
/// (DESIGN.md §10).
pub const MIN_FRAME_DITS: usize = 8;

/// Upper band edge of the POL power-law fit (Hz).
pub const POWER_LAW_F_MAX_HZ: f64 = 10.0;

/// What the core gave for one DIT, per baseline (canonical order 12, 13, 14, 23, 24, 34) and
/// telescope.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DitSample {
    /// Wrapped residual OPD against the set point, modulation removed (µm).
    pub res_um: [f64; 6],
    /// Pseudo-open-loop OPD (µm), NaN when unavailable.
    pub pol_um: [f64; 6],
    /// S/N of the baseline, 0 when invalid.
    pub snr: [f64; 6],
    /// Phase variance Var Φ (rad², Eq. "eq:varPhi"), +∞ when invalid.
    pub var_phi: [f64; 6],
    /// The baseline is tracked (state TRACKING and weight > 0).
    pub tracked: [bool; 6],
    /// The telescope is flagged lost.
    pub lost: [bool; 4],
    /// The group-delay controller made a 2π jump on the baseline this DIT.
    pub gd_jump: [bool; 6],
    /// The POL's fringe order was corrected at this DIT ([`crate::analysis::pol`]).
    pub order_changed: [bool; 6],
}

/// One line of the residual table: one baseline over one window (module documentation for the
/// definitions).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ResidualRow {
    /// What the row covers: `"frame K"` or `"exposure"` (the tables' `scope`: `window` is a
    /// reserved word of SQL).
    pub scope: String,
    /// Science frame index K (None for the exposure).
    pub science_frame: Option<u64>,
    /// Window start (s since acquisition start): `K·DIT₂`, or the first DIT's time.
    pub t_start_s: f64,
    /// Window end (s): `(K+1)·DIT₂`, or the last DIT's time plus one DIT period.
    pub t_end_s: f64,
    /// Baseline name, `"12"` … `"34"`.
    pub baseline: &'static str,
    /// DITs in the window.
    pub n_dit: usize,
    /// DITs where the baseline is tracked.
    pub n_tracked: usize,
    /// RMS of the residual OPD about its window mean over the tracked DITs (nm).
    pub rms_nm: f64,
    /// `sqrt(max(rms² − noise², 0))` (nm).
    pub rms_nm_noise_subtracted: f64,
    /// Measurement noise `(λ0/2π)·sqrt⟨Var Φ⟩` over the tracked DITs (nm).
    pub noise_nm: f64,
    /// Median S/N over the tracked DITs.
    pub median_snr: f64,
    /// Tracked DITs / DITs.
    pub tracking_ratio: f64,
    /// Tracked DITs with a GD 2π jump.
    pub fringe_jumps: u32,
    /// Flux drop-out events of the baseline's telescopes.
    pub dropouts: u32,
    /// `exp(−σ²/2)`, σ the noise-subtracted residual in rad at λ0.
    pub contrast_loss: f64,
    /// RMS of the POL about its window mean (nm).
    pub pol_rms_nm: f64,
    /// Exponent α of the POL PSD power law below 10 Hz.
    pub pol_psd_slope: f64,
    /// Amplitude A of the POL PSD power law: density at 1 Hz (µm²/Hz).
    pub pol_psd_amplitude: f64,
    /// −3 dB cut-off of the rejection residual PSD / POL PSD (Hz), NaN where not computable.
    pub cutoff_3db_hz: f64,
    /// Corrections of the POL's fringe order in the window.
    pub pol_order_changes: u32,
    /// The set point of the window's residual: `"STEPS"` (the recorded modulation), `"DIT
    /// rule"` (the re-run core's schedule) or `"mixed"`.
    pub set_point: &'static str,
}

/// Names of [`ResidualRow::row_values`], in order (the string fields `scope` and `baseline`
/// excluded; `science_frame` is NaN for the exposure here, −1 in the tables).
pub const RESIDUAL_COLUMNS: &[&str] = &[
    "science_frame",
    "t_start_s",
    "t_end_s",
    "n_dit",
    "n_tracked",
    "rms_nm",
    "rms_nm_noise_subtracted",
    "noise_nm",
    "median_snr",
    "tracking_ratio",
    "fringe_jumps",
    "dropouts",
    "contrast_loss",
    "pol_rms_nm",
    "pol_psd_slope",
    "pol_psd_amplitude",
    "cutoff_3db_hz",
    "pol_order_changes",
];

/// A window whose DITs had both set points.
const MIXED: &str = "mixed";

/// The set points a row can name, as [`ResidualRow::set_point`] holds them.
const SET_POINTS: [&str; 3] = [
    SetPointSource::Steps.as_str(),
    SetPointSource::DitRule.as_str(),
    MIXED,
];

impl ResidualRow {
    /// Appends the row to `out` in a private binary form (native-endian, for a scratch file
    /// read back by the same program with [`ResidualRow::decode`]): the baseline and the set
    /// point by their index, the scope's bytes, then [`ResidualRow::row_values`].
    pub fn encode(&self, out: &mut Vec<u8>) {
        let index = |names: &[&str], name: &str| {
            names
                .iter()
                .position(|n| *n == name)
                .map_or(u8::MAX, |i| i as u8)
        };
        out.push(index(&BASELINE_NAMES, self.baseline));
        out.push(index(&SET_POINTS, self.set_point));
        out.extend_from_slice(&(self.scope.len() as u64).to_ne_bytes());
        out.extend_from_slice(self.scope.as_bytes());
        for v in self.row_values() {
            out.extend_from_slice(&v.to_ne_bytes());
        }
    }

    /// The row at the start of `bytes` (advanced past it), as [`ResidualRow::encode`] wrote it;
    /// None when `bytes` does not start with a whole row.
    pub fn decode(bytes: &mut &[u8]) -> Option<ResidualRow> {
        let b = *bytes;
        let (&[baseline, set_point], b) = b.split_first_chunk::<2>()?;
        let (len, b) = b.split_first_chunk::<8>()?;
        let len = usize::try_from(u64::from_ne_bytes(*len)).ok()?;
        let (scope, mut b) = (b.get(..len)?, b.get(len..)?);
        let mut v = [0.0; RESIDUAL_COLUMNS.len()];
        for x in &mut v {
            let (h, t) = b.split_first_chunk::<8>()?;
            *x = f64::from_ne_bytes(*h);
            b = t;
        }
        let row = ResidualRow {
            scope: String::from_utf8(scope.to_vec()).ok()?,
            science_frame: (!v[0].is_nan()).then_some(v[0] as u64),
            t_start_s: v[1],
            t_end_s: v[2],
            baseline: BASELINE_NAMES.get(usize::from(baseline))?,
            n_dit: v[3] as usize,
            n_tracked: v[4] as usize,
            rms_nm: v[5],
            rms_nm_noise_subtracted: v[6],
            noise_nm: v[7],
            median_snr: v[8],
            tracking_ratio: v[9],
            fringe_jumps: v[10] as u32,
            dropouts: v[11] as u32,
            contrast_loss: v[12],
            pol_rms_nm: v[13],
            pol_psd_slope: v[14],
            pol_psd_amplitude: v[15],
            cutoff_3db_hz: v[16],
            pol_order_changes: v[17] as u32,
            set_point: SET_POINTS.get(usize::from(set_point))?,
        };
        *bytes = b;
        Some(row)
    }

    /// The numeric fields in the order of [`RESIDUAL_COLUMNS`] (counts as f64, exactly).
    pub fn row_values(&self) -> Vec<f64> {
        vec![
            self.science_frame.map_or(f64::NAN, |k| k as f64),
            self.t_start_s,
            self.t_end_s,
            self.n_dit as f64,
            self.n_tracked as f64,
            self.rms_nm,
            self.rms_nm_noise_subtracted,
            self.noise_nm,
            self.median_snr,
            self.tracking_ratio,
            f64::from(self.fringe_jumps),
            f64::from(self.dropouts),
            self.contrast_loss,
            self.pol_rms_nm,
            self.pol_psd_slope,
            self.pol_psd_amplitude,
            self.cutoff_3db_hz,
            f64::from(self.pol_order_changes),
        ]
    }
}

/// A bounded-memory median (and quantile) estimator for positive values: a fixed histogram of
/// [`LogHistogram::BINS_PER_DECADE`] log-spaced bins per decade over
/// [[`LogHistogram::LO`], [`LogHistogram::HI`]).
///
/// A quantile is returned as the geometric centre of the bin holding the order statistic, so it is
/// within [`LogHistogram::RELATIVE_ACCURACY`] (`10^(1/2000) − 1` ≈ 1.15e-3) relative of it; the
/// median of an even count is the mean of the two middle order statistics' estimates (within the
/// same relative accuracy of the exact median). Values below `LO` (including 0, the S/N of an
/// invalid DIT) count as 0, values at or above `HI` as `HI`; non-finite values are ignored.
/// Memory: `7 × 1000` counters, whatever the number of values.
#[derive(Debug, Clone)]
pub struct LogHistogram {
    /// Lower edge of the first bin ([`LogHistogram::LO`] by default).
    lo: f64,
    /// Upper edge of the last bin.
    hi: f64,
    counts: Vec<u32>,
    /// The bins counted in lie in `touched.0 ..= touched.1` (`None`: none): clearing and the
    /// quantiles only visit those, a few hundred of the 7000 for the S/N of one science frame.
    touched: Option<(usize, usize)>,
    under: u64,
    over: u64,
    n: u64,
}

/// Where a value falls in a [`LogHistogram`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slot {
    /// NaN or infinite: not counted.
    NotFinite,
    /// Below the first bin.
    Under,
    /// At or above the last bin's upper edge.
    Over,
    /// Bin index.
    Bin(usize),
}

impl Default for LogHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LogHistogram {
    /// Lower edge of the first bin.
    pub const LO: f64 = 1e-3;
    /// Upper edge of the last bin.
    pub const HI: f64 = 1e4;
    /// Bins per decade.
    pub const BINS_PER_DECADE: usize = 1000;
    /// Largest relative error of a quantile inside `[LO, HI)`: half a bin in log,
    /// `10^(1/(2·BINS_PER_DECADE)) − 1`.
    pub const RELATIVE_ACCURACY: f64 = 1.1519e-3;
    const DECADES: usize = 7;

    /// An empty histogram over [`LogHistogram::LO`, `LogHistogram::HI`).
    pub fn new() -> Self {
        Self::with_range(Self::LO, Self::DECADES)
    }

    /// An empty histogram over `[lo, lo·10^decades)` with the same bins per decade (and so the
    /// same relative accuracy), e.g. phase variances in rad² reach far below 1e-3.
    pub fn with_range(lo: f64, decades: usize) -> Self {
        let decades = decades.max(1);
        Self {
            lo,
            hi: Self::upper_edge(lo, decades),
            counts: vec![0; decades * Self::BINS_PER_DECADE],
            touched: None,
            under: 0,
            over: 0,
            n: 0,
        }
    }

    fn upper_edge(lo: f64, decades: usize) -> f64 {
        lo * 10f64.powi(decades as i32)
    }

    /// Empties it (keeps the memory).
    pub fn clear(&mut self) {
        if let Some((first, last)) = self.touched.take() {
            self.counts[first..=last].fill(0);
        }
        self.under = 0;
        self.over = 0;
        self.n = 0;
    }

    /// Values counted (the finite ones pushed).
    pub fn len(&self) -> u64 {
        self.n
    }

    /// No value counted.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Counts one value.
    pub fn push(&mut self, v: f64) {
        self.push_slot(self.slot(v));
    }

    /// Where `v` falls in this histogram, or in any other of the same range (the same `lo` and
    /// number of decades): one logarithm for a value counted in several windows.
    pub fn slot(&self, v: f64) -> Slot {
        if !v.is_finite() {
            Slot::NotFinite
        } else if v < self.lo {
            Slot::Under
        } else if v >= self.hi {
            Slot::Over
        } else if self.lo == Self::LO && self.counts.len() == Self::DECADES * Self::BINS_PER_DECADE
        {
            Slot::Bin(DefaultBins::get().bin(v))
        } else {
            Slot::Bin(bin_by_log(v, self.lo))
        }
    }

    /// Counts the value of `slot` (from [`LogHistogram::slot`] of a histogram of this range).
    pub fn push_slot(&mut self, slot: Slot) {
        match slot {
            Slot::NotFinite => return,
            Slot::Under => self.under += 1,
            Slot::Over => self.over += 1,
            Slot::Bin(b) => {
                let b = b.min(self.counts.len() - 1);
                self.counts[b] = self.counts[b].saturating_add(1);
                self.touched = Some(match self.touched {
                    Some((first, last)) => (first.min(b), last.max(b)),
                    None => (b, b),
                });
            }
        }
        self.n += 1;
    }

    /// The estimate of the order statistic of 0-based rank `r < len()`.
    fn at_rank(&self, r: u64) -> f64 {
        if r < self.under {
            return 0.0;
        }
        let mut cum = self.under;
        let Some((first, last)) = self.touched else {
            return self.hi;
        };
        for (b, &c) in self.counts.iter().enumerate().take(last + 1).skip(first) {
            cum += u64::from(c);
            if r < cum {
                let e = (b as f64 + 0.5) / Self::BINS_PER_DECADE as f64;
                return self.lo * 10f64.powf(e);
            }
        }
        self.hi
    }

    /// The median estimate, NaN when empty.
    pub fn median(&self) -> f64 {
        if self.n == 0 {
            return f64::NAN;
        }
        let (lo, hi) = ((self.n - 1) / 2, self.n / 2);
        if lo == hi {
            self.at_rank(lo)
        } else {
            0.5 * (self.at_rank(lo) + self.at_rank(hi))
        }
    }
}

/// The bin of `v ∈ [lo, lo·10^decades)`: the definition, which [`DefaultBins`] reproduces.
fn bin_by_log(v: f64, lo: f64) -> usize {
    ((v / lo).log10() * LogHistogram::BINS_PER_DECADE as f64) as usize
}

/// [`bin_by_log`] for the default range without a logarithm: the S/N of every DIT and baseline
/// is binned (six logarithms per DIT were 1.3 % of a replay's CPU). The table holds, for each
/// bin, the smallest double that [`bin_by_log`] puts in it, found from `LO·10^(b/1000)` by
/// stepping one ulp at a time, so the bins are the definition's own (for a `log10` that does not
/// decrease, as every libm's is near these values; the tests check each edge ±64 ulps). A
/// double's bits above the 43rd (its exponent and 9 mantissa bits) name a cell narrower than a
/// bin, `1 + 2⁻⁹` against `10^(1/1000) = 1 + 2.3e-3` in ratio, so at most one edge lies past a
/// cell's first value: one comparison finds the bin.
struct DefaultBins {
    /// `edges[b]`: the smallest double of bin `b` (`edges[0] = LO`), then `+∞`.
    edges: Vec<f64>,
    /// The bin of each cell's first double in `[LO, HI)`.
    first: Vec<u16>,
}

impl DefaultBins {
    const CELL_SHIFT: u32 = 43;

    fn get() -> &'static DefaultBins {
        static BINS: std::sync::OnceLock<DefaultBins> = std::sync::OnceLock::new();
        BINS.get_or_init(DefaultBins::new)
    }

    fn new() -> DefaultBins {
        let lo = LogHistogram::LO;
        let n_bins = LogHistogram::DECADES * LogHistogram::BINS_PER_DECADE;
        let per_decade = LogHistogram::BINS_PER_DECADE as f64;
        let mut edges = Vec::with_capacity(n_bins + 2);
        edges.push(lo);
        // Bin `n_bins` is what rounding may give just below `HI` (`push_slot` clamps it).
        for b in 1..=n_bins {
            let mut x = lo * 10f64.powf(b as f64 / per_decade);
            if bin_by_log(x, lo) >= b {
                while bin_by_log(x.next_down(), lo) >= b {
                    x = x.next_down();
                }
            } else {
                while bin_by_log(x, lo) < b {
                    x = x.next_up();
                }
            }
            edges.push(x);
        }
        edges.push(f64::INFINITY);
        let first_cell = lo.to_bits() >> Self::CELL_SHIFT;
        let hi = LogHistogram::upper_edge(lo, LogHistogram::DECADES);
        let last_cell = hi.next_down().to_bits() >> Self::CELL_SHIFT;
        let mut b = 0;
        let first = (first_cell..=last_cell)
            .map(|cell| {
                let start = f64::from_bits(cell << Self::CELL_SHIFT).max(lo);
                while edges[b + 1] <= start {
                    b += 1;
                }
                b as u16
            })
            .collect();
        DefaultBins { edges, first }
    }

    /// The bin of `v` in the default histogram's range (`LogHistogram::slot` checked it).
    #[inline]
    fn bin(&self, v: f64) -> usize {
        let cell =
            (v.to_bits() >> Self::CELL_SHIFT) - (LogHistogram::LO.to_bits() >> Self::CELL_SHIFT);
        let b = usize::from(self.first[cell as usize]);
        b + usize::from(v >= self.edges[b + 1])
    }
}

/// Running mean and sum of squared deviations (Welford), of the six baselines, two to a lane
/// pair (`n` counts as a float, exact below 2⁵³).
#[derive(Debug, Clone, Copy, Default)]
struct Moments {
    n: [f64x2; 3],
    mean: [f64x2; 3],
    m2: [f64x2; 3],
}

impl Moments {
    /// Adds `x` to the baselines of lane pair `c` where `take` is set: for those, the scalar
    /// update `n += 1; d = x − mean; mean += d/n; m2 += d·(x − mean)`, bit for bit.
    #[inline(always)]
    fn push_where(&mut self, c: usize, take: f64x2, x: f64x2) {
        let n = count_where(take, self.n[c]);
        let d = x - self.mean[c];
        let mean = take.select(self.mean[c] + d / n, self.mean[c]);
        self.m2[c] = take.select(self.m2[c] + d * (x - mean), self.m2[c]);
        self.mean[c] = mean;
        self.n[c] = n;
    }

    /// Population standard deviation of baseline `b`, NaN when empty.
    fn rms(&self, b: usize) -> f64 {
        let (n, m2) = (lane(&self.n, b), lane(&self.m2, b));
        if n == 0.0 {
            f64::NAN
        } else {
            (m2 / n).max(0.0).sqrt()
        }
    }
}

/// Baseline `b` of lanes holding the six baselines.
fn lane(v: &[f64x2; 3], b: usize) -> f64 {
    v[b / 2].to_array()[b % 2]
}

/// A count of lanes as a row's integer (exact: counts stay far below 2⁵³).
fn count(v: &[f64x2; 3], b: usize) -> usize {
    lane(v, b) as usize
}

/// The six baselines' accumulators over one window: the sums and counts in lanes
/// ([`crate::lanes`]), the S/N histograms and the spectra baseline by baseline.
#[derive(Debug)]
struct WindowAcc {
    n_dit: usize,
    /// DITs of each set-point source (STEPS, DIT rule).
    sources: [usize; 2],
    n_tracked: [f64x2; 3],
    res: Moments,
    pol: Moments,
    var_sum: [f64x2; 3],
    var_n: [f64x2; 3],
    jumps: [f64x2; 3],
    dropouts: [f64x2; 3],
    order_changes: [f64x2; 3],
    snr: [LogHistogram; NB],
    /// POL (first) and residual (second) spectra.
    psd: [Option<WelchPair>; NB],
    /// The window's POL has been finite once: the spectra start there.
    psd_started: [bool; NB],
}

impl WindowAcc {
    fn new(rate_hz: f64, nperseg: usize) -> Self {
        Self {
            n_dit: 0,
            sources: [0; 2],
            n_tracked: [f64x2::ZERO; 3],
            res: Moments::default(),
            pol: Moments::default(),
            var_sum: [f64x2::ZERO; 3],
            var_n: [f64x2::ZERO; 3],
            jumps: [f64x2::ZERO; 3],
            dropouts: [f64x2::ZERO; 3],
            order_changes: [f64x2::ZERO; 3],
            snr: std::array::from_fn(|_| LogHistogram::new()),
            psd: std::array::from_fn(|_| WelchPair::new(rate_hz, nperseg).ok()),
            psd_started: [false; NB],
        }
    }

    /// One DIT; `snr[b]` is where baseline `b`'s S/N falls in the S/N histograms.
    fn push(
        &mut self,
        s: &DitSample,
        dropout: &[bool; NB],
        snr: &[Slot; NB],
        source: SetPointSource,
    ) {
        self.n_dit += 1;
        self.sources[(source == SetPointSource::DitRule) as usize] += 1;
        let flags = |f: &[bool; NB], c: usize| mask(f[2 * c], f[2 * c + 1]);
        for c in 0..3 {
            let tracked = flags(&s.tracked, c);
            let res = load(&s.res_um, c);
            let var = load(&s.var_phi, c);
            let pol = load(&s.pol_um, c);
            self.order_changes[c] = count_where(flags(&s.order_changed, c), self.order_changes[c]);
            self.n_tracked[c] = count_where(tracked, self.n_tracked[c]);
            self.res.push_where(c, tracked & finite(res), res);
            let var_ok = tracked & finite(var);
            self.var_sum[c] = add_where(var_ok, self.var_sum[c], var);
            self.var_n[c] = count_where(var_ok, self.var_n[c]);
            self.jumps[c] = count_where(tracked & flags(&s.gd_jump, c), self.jumps[c]);
            self.pol.push_where(c, finite(pol), pol);
            self.dropouts[c] = count_where(flags(dropout, c), self.dropouts[c]);
        }
        for b in 0..NB {
            let tracked = s.tracked[b];
            if tracked {
                self.snr[b].push_slot(snr[b]);
            }
            // The POL's first DITs are NaN (the piezo history fills up): counted in, they would
            // spoil the first segment, which is the only one of an exposure shorter than 4096
            // DITs.
            self.psd_started[b] |= s.pol_um[b].is_finite();
            if let (Some(w), true) = (&mut self.psd[b], self.psd_started[b]) {
                let res = if tracked && s.res_um[b].is_finite() {
                    s.res_um[b]
                } else {
                    f64::NAN
                };
                w.push(s.pol_um[b], res);
            }
        }
    }

    /// The statistics of baseline `b` as a row (its histogram and spectra emptied; the sums are
    /// emptied for all six baselines by [`WindowAcc::clear`]).
    fn take_row(
        &mut self,
        b: usize,
        lambda0_um: f64,
        window: String,
        science_frame: Option<u64>,
        t_start_s: f64,
        t_end_s: f64,
    ) -> ResidualRow {
        let rms_um = self.res.rms(b);
        let (var_sum, var_n) = (lane(&self.var_sum, b), count(&self.var_n, b));
        let noise_um2 = if var_n > 0 && lambda0_um.is_finite() && lambda0_um > 0.0 {
            (lambda0_um / (2.0 * std::f64::consts::PI)).powi(2) * (var_sum / var_n as f64)
        } else {
            f64::NAN
        };
        let ns_um = (rms_um * rms_um - noise_um2).max(0.0).sqrt();
        let ns_um = if rms_um.is_finite() && noise_um2.is_finite() {
            ns_um
        } else {
            f64::NAN
        };
        let sigma_rad = 2.0 * std::f64::consts::PI * ns_um / lambda0_um;
        let (pol_psd, res_psd): (Option<Psd>, Option<Psd>) = match self.psd[b].as_mut() {
            Some(w) => {
                let (p, r) = w.finish_and_reset();
                (p.ok(), r.ok())
            }
            None => (None, None),
        };
        let fit = pol_psd
            .as_ref()
            .and_then(|p| p.fit_power_law(0.0, POWER_LAW_F_MAX_HZ).ok())
            .filter(|f| f.n_points >= 3);
        let cutoff = match (&res_psd, &pol_psd) {
            (Some(r), Some(p)) => cutoff_3db(&p.frequency_hz, &rejection(r, p)).unwrap_or(f64::NAN),
            _ => f64::NAN,
        };
        let n_tracked = count(&self.n_tracked, b);
        let row = ResidualRow {
            scope: window,
            science_frame,
            t_start_s,
            t_end_s,
            baseline: BASELINE_NAMES[b],
            n_dit: self.n_dit,
            n_tracked,
            rms_nm: 1e3 * rms_um,
            rms_nm_noise_subtracted: 1e3 * ns_um,
            noise_nm: 1e3 * noise_um2.sqrt(),
            median_snr: self.snr[b].median(),
            tracking_ratio: if self.n_dit > 0 {
                n_tracked as f64 / self.n_dit as f64
            } else {
                f64::NAN
            },
            fringe_jumps: count(&self.jumps, b) as u32,
            dropouts: count(&self.dropouts, b) as u32,
            contrast_loss: (-0.5 * sigma_rad * sigma_rad).exp(),
            pol_rms_nm: 1e3 * self.pol.rms(b),
            pol_psd_slope: fit.map_or(f64::NAN, |f| f.exponent),
            pol_psd_amplitude: fit.map_or(f64::NAN, |f| f.amplitude),
            cutoff_3db_hz: cutoff,
            pol_order_changes: count(&self.order_changes, b) as u32,
            set_point: match self.sources {
                [_, 0] => SetPointSource::Steps.as_str(),
                [0, _] => SetPointSource::DitRule.as_str(),
                _ => MIXED,
            },
        };
        self.snr[b].clear();
        self.psd_started[b] = false;
        row
    }

    /// The six rows of the window, then the window empty (the Welch estimators are emptied by
    /// `take_row`).
    fn take_rows(
        &mut self,
        lambda0_um: f64,
        window: &str,
        science_frame: Option<u64>,
        (t_start_s, t_end_s): (f64, f64),
    ) -> [ResidualRow; NB] {
        let rows = std::array::from_fn(|b| {
            self.take_row(
                b,
                lambda0_um,
                window.to_string(),
                science_frame,
                t_start_s,
                t_end_s,
            )
        });
        self.clear();
        rows
    }

    /// Empties the sums and counts.
    fn clear(&mut self) {
        self.n_dit = 0;
        self.sources = [0; 2];
        self.n_tracked = [f64x2::ZERO; 3];
        self.res = Moments::default();
        self.pol = Moments::default();
        self.var_sum = [f64x2::ZERO; 3];
        self.var_n = [f64x2::ZERO; 3];
        self.jumps = [f64x2::ZERO; 3];
        self.dropouts = [f64x2::ZERO; 3];
        self.order_changes = [f64x2::ZERO; 3];
    }
}

/// Accumulates the residual tables of one exposure, DIT by DIT, in memory independent of the
/// exposure's length (module documentation).
#[derive(Debug)]
pub struct ResidualAccumulator {
    lambda0_um: f64,
    rate_hz: f64,
    science_dit_s: f64,
    /// The current science frame's index and accumulators.
    frame: Option<u64>,
    /// The current frame's first and last DIT times (s), when frames are given by the caller.
    frame_times: Option<(f64, f64)>,
    frame_acc: WindowAcc,
    exposure_acc: WindowAcc,
    prev_lost: Option<[bool; 4]>,
    t_first: f64,
    t_last: f64,
    rows: Vec<ResidualRow>,
}

impl ResidualAccumulator {
    /// An accumulator for an exposure sampled at `rate_hz` (DIT rate, Hz), science frames of
    /// `science_dit_s` (s; 0.5 when not finite and positive), about `n_frames_hint` DITs (sets the
    /// exposure's Welch segment, `min(4096, N)`; 4096 below 2) and the wavelength `lambda0_um` of
    /// the noise term (2.2 µm for the K band).
    ///
    /// An invalid rate leaves the PSD columns NaN; an invalid wavelength the noise columns.
    pub fn new(lambda0_um: f64, rate_hz: f64, science_dit_s: f64, n_frames_hint: usize) -> Self {
        let science_dit_s = if science_dit_s.is_finite() && science_dit_s > 0.0 {
            science_dit_s
        } else {
            0.5
        };
        let n_exp = if n_frames_hint >= 2 {
            n_frames_hint.min(4096)
        } else {
            4096
        };
        let per_frame = if rate_hz.is_finite() && rate_hz > 0.0 {
            ((science_dit_s * rate_hz).round() as usize).clamp(2, 4096)
        } else {
            2
        };
        Self {
            lambda0_um,
            rate_hz,
            science_dit_s,
            frame: None,
            frame_times: None,
            frame_acc: WindowAcc::new(rate_hz, per_frame),
            exposure_acc: WindowAcc::new(rate_hz, n_exp),
            prev_lost: None,
            t_first: f64::INFINITY,
            t_last: f64::NEG_INFINITY,
            rows: Vec::new(),
        }
    }

    /// The science frame of a time (s), None for a non-finite or negative one. A relative 1e-9 is
    /// added before flooring so that a boundary time `k·DIT₂` computed in floating point starts
    /// frame `k`.
    fn frame_of(&self, time_s: f64) -> Option<u64> {
        if !(time_s.is_finite() && time_s >= 0.0) {
            return None;
        }
        let q = time_s / self.science_dit_s;
        Some((q + 1e-9 * q.max(1.0)).floor() as u64)
    }

    /// Closes the current science frame: its rows (when it has at least [`MIN_FRAME_DITS`] DITs).
    fn close_frame(&mut self) {
        let Some(k) = self.frame.take() else { return };
        let enough = self.frame_acc.n_dit >= MIN_FRAME_DITS;
        let (t0, t1) = match self.frame_times.take() {
            Some((first, last)) => (first, last + self.dit_s()),
            None => (
                k as f64 * self.science_dit_s,
                (k + 1) as f64 * self.science_dit_s,
            ),
        };
        let rows =
            self.frame_acc
                .take_rows(self.lambda0_um, &format!("frame {k}"), Some(k), (t0, t1));
        if enough {
            self.rows.extend(rows);
        }
    }

    /// The DIT period (s), 0 without a valid rate.
    fn dit_s(&self) -> f64 {
        if self.rate_hz.is_finite() && self.rate_hz > 0.0 {
            1.0 / self.rate_hz
        } else {
            0.0
        }
    }

    /// Adds one DIT at `time_s` (s since the acquisition start), its science frame by the DIT
    /// rule (frame `k` is `[k, k+1)·DIT₂`; the row's window is that interval).
    pub fn push(&mut self, time_s: f64, s: &DitSample) {
        let frame = self.frame_of(time_s);
        self.push_dit(frame, time_s, SetPointSource::DitRule, s);
    }

    /// Adds one DIT of science frame `frame` (frames given by the caller, e.g. the recorded
    /// `STEPS` runs of [`crate::analysis::set_point`], in order; a new index closes the current
    /// frame), whose residual is against the set point of `source`. The frame's row spans its
    /// first DIT's time to its last's plus one DIT.
    pub fn push_in_frame(
        &mut self,
        frame: u64,
        time_s: f64,
        source: SetPointSource,
        s: &DitSample,
    ) {
        if self.frame != Some(frame) {
            self.close_frame();
        }
        let (first, _) = *self.frame_times.get_or_insert((time_s, time_s));
        self.frame_times = Some((first, time_s));
        self.push_dit(Some(frame), time_s, source, s);
    }

    fn push_dit(&mut self, frame: Option<u64>, time_s: f64, source: SetPointSource, s: &DitSample) {
        if frame.is_some() && frame != self.frame {
            self.close_frame();
            self.frame = frame;
        }
        if time_s.is_finite() {
            self.t_first = self.t_first.min(time_s);
            self.t_last = self.t_last.max(time_s);
        }
        let prev = self.prev_lost.unwrap_or(s.lost);
        self.prev_lost = Some(s.lost);
        let dropout: [bool; NB] = std::array::from_fn(|b| {
            let (i, j) = BASELINES[b];
            (s.lost[i] || s.lost[j]) && !(prev[i] || prev[j])
        });
        // The frame's and the exposure's S/N histograms have the same bins.
        let snr: [Slot; NB] = std::array::from_fn(|b| self.exposure_acc.snr[b].slot(s.snr[b]));
        self.exposure_acc.push(s, &dropout, &snr, source);
        if frame.is_some() {
            self.frame_acc.push(s, &dropout, &snr, source);
        }
    }

    /// Takes the rows of the science frames completed so far (for a writer that streams them);
    /// [`ResidualAccumulator::finish`] then returns only the rest.
    pub fn drain_rows(&mut self) -> Vec<ResidualRow> {
        std::mem::take(&mut self.rows)
    }

    /// The rows not yet drained: the science frames (in order, six baselines each), then the
    /// exposure's six.
    pub fn finish(mut self) -> Vec<ResidualRow> {
        self.close_frame();
        let (t0, t1) = if self.t_first <= self.t_last {
            (self.t_first, self.t_last + self.dit_s())
        } else {
            (f64::NAN, f64::NAN)
        };
        let rows = self
            .exposure_acc
            .take_rows(self.lambda0_um, "exposure", None, (t0, t1));
        self.rows.extend(rows);
        self.rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The table's bins are the logarithm's, exactly: at every edge and 64 ulps either side (where
    /// a `log10` that decreased anywhere would show), at the range's ends, and for 400 000 values
    /// spread over the seven decades, half of them log-uniform and half uniform in bits.
    #[test]
    fn default_bins_are_the_logarithms_bins() {
        use rand::{Rng, SeedableRng};
        let h = LogHistogram::new();
        let lo = LogHistogram::LO;
        let by_table = |v: f64| match h.slot(v) {
            Slot::Bin(b) => Some(b),
            _ => None,
        };
        let in_range = |v: f64| v >= lo && v < h.hi;
        let bins = DefaultBins::get();
        let n_bins = LogHistogram::DECADES * LogHistogram::BINS_PER_DECADE;
        assert_eq!(bins.edges.len(), n_bins + 2);
        for b in 0..=n_bins {
            let edge = bins.edges[b];
            assert_eq!(bin_by_log(edge, lo), b, "edge {b} = {edge:e}");
            if b > 0 {
                assert_eq!(bin_by_log(edge.next_down(), lo), b - 1, "below edge {b}");
                assert!(
                    edge / bins.edges[b - 1] > 1.0 + 2f64.powi(-9),
                    "edges {b} too close"
                );
            }
            let mut x = edge;
            for _ in 0..64 {
                x = x.next_down();
            }
            for _ in 0..129 {
                if in_range(x) {
                    assert_eq!(by_table(x), Some(bin_by_log(x, lo)), "{x:e} near edge {b}");
                }
                x = x.next_up();
            }
        }
        assert_eq!(by_table(lo), Some(0));
        let top = h.hi.next_down();
        assert_eq!(by_table(top), Some(bin_by_log(top, lo)));
        assert_eq!(h.slot(lo.next_down()), Slot::Under);
        assert_eq!(h.slot(h.hi), Slot::Over);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(19);
        let (lo_bits, hi_bits) = (lo.to_bits(), h.hi.to_bits());
        for _ in 0..200_000 {
            let log_uniform = lo * 10f64.powf(rng.random_range(0.0..7.0));
            let bit_uniform = f64::from_bits(rng.random_range(lo_bits..hi_bits));
            for v in [log_uniform, bit_uniform] {
                if in_range(v) {
                    assert_eq!(by_table(v), Some(bin_by_log(v, lo)), "{v:e}");
                }
            }
        }
    }

    /// Rows come back from their scratch form as they were: every field, NaN payloads and the
    /// exposure's missing frame number included, one after the other; a cut row is refused.
    #[test]
    fn rows_come_back_from_their_scratch_form() {
        let row = |k: Option<u64>, b: usize, set_point: &'static str, x: f64| ResidualRow {
            scope: k.map_or("exposure".into(), |k| format!("frame {k}")),
            science_frame: k,
            t_start_s: x,
            t_end_s: x + 0.5,
            baseline: BASELINE_NAMES[b],
            n_dit: 454,
            n_tracked: 450,
            rms_nm: 137.25,
            rms_nm_noise_subtracted: f64::NAN,
            noise_nm: 1e-300,
            median_snr: -0.0,
            tracking_ratio: 450.0 / 454.0,
            fringe_jumps: 3,
            dropouts: 1,
            contrast_loss: 0.75,
            pol_rms_nm: f64::INFINITY,
            pol_psd_slope: -2.0,
            pol_psd_amplitude: f64::from_bits(0x7ff8_0000_dead_beef),
            cutoff_3db_hz: 13.5,
            pol_order_changes: u32::MAX,
            set_point,
        };
        let rows = [
            row(Some(0), 0, SET_POINTS[0], 0.0),
            row(Some(123_456_789), 5, SET_POINTS[1], 61.5),
            row(None, 3, SET_POINTS[2], f64::NAN),
        ];
        let mut bytes = vec![];
        for r in &rows {
            r.encode(&mut bytes);
        }
        let mut rest = &bytes[..];
        for r in &rows {
            let back = ResidualRow::decode(&mut rest).expect("a whole row");
            assert_eq!(
                (
                    &back.scope,
                    back.science_frame,
                    back.baseline,
                    back.set_point
                ),
                (&r.scope, r.science_frame, r.baseline, r.set_point)
            );
            let bits = |v: Vec<f64>| v.into_iter().map(f64::to_bits).collect::<Vec<_>>();
            assert_eq!(bits(back.row_values()), bits(r.row_values()));
            assert_eq!(
                (back.n_dit, back.pol_order_changes),
                (r.n_dit, r.pol_order_changes)
            );
        }
        assert!(rest.is_empty());
        let mut cut = &bytes[..bytes.len() - 1];
        for _ in 0..2 {
            assert!(ResidualRow::decode(&mut cut).is_some());
        }
        assert!(ResidualRow::decode(&mut cut).is_none(), "a cut row");
    }
}
