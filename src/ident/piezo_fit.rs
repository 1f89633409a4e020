//! Identification of the piezo (and delay-line) transfer function from a PIEZOTF (VLTITF)
//! recording, as the ESO pipeline's `gravity_piezo` recipe does it (DESIGN.md §5 "Piezo").
//!
//! Model (DESIGN.md §4 "Piezo model"; the taps of the paper's Table "tb:gain", their Bode curves
//! in Fig. "fig:bode"): per beam `t` a FIR of `K` taps (5 by default) from command to phase,
//! tap `k` at a delay of `k` DIT. For baseline `b = (i, j)`, with the sign convention of `M`
//! (`OPD_ij = P_j − P_i`, [`crate::geometry`]):
//!
//! `ΔΦ_b,n = Σ_{k=1..K} (a_{j,k} u_{j,n−k} − a_{i,k} u_{i,n−k})`.
//!
//! The six baselines are fitted jointly for the `4K` unknowns by linear least squares (normal
//! equations, Cholesky). Projecting the baselines to pistons with `M†` first would lose a factor
//! 3/4 (DESIGN.md §5). Before the fit the recorded phase (OPDC `OPD`, wrapped) is unwrapped in time
//! and both the phase and the command are high-passed by removing a centred moving average of
//! odd length `L` (201 by default). The moving average is linear and time invariant, so it
//! commutes with the FIR: the model holds exactly between the filtered series, on the samples
//! where the whole window lies inside the data (`L/2` samples are dropped at each end of each
//! contiguous segment, and `K` more at the start for the FIR history).
//!
//! Gaps in `TIME` (steps > 1.5× the median) and rows with a non-finite value split the recording
//! into segments; each segment is unwrapped and filtered on its own and all contribute to the same
//! normal equations; segments too short for the filter are skipped.
//!
//! From the taps: `G_piezo = Σ a_k`, the tap-weighted pure delay, the −90° frequency and the
//! Bode table ([`crate::ident::piezo`]). The residual RMS is given per baseline and per beam
//! (the RMS over the three baselines of the beam).
//!
//! Units. PIEZOTF: command = `PIEZO_DL_OFFSET` (V), taps in rad/V. VLTITF: command =
//! `VLTI_DL_OFFSET` (m) converted to radians of phase at λ0, `(2π/λ0)·DL` (DESIGN.md §10), so the
//! taps are in rad/rad (1 for a perfect delay line); multiply by `2π/λ0` for rad/m.
//!
//! Effective wavelength. The phase delay `Φ = arg Σ_λ Γ_λ` is measured at the effective
//! wavelength of the band, not at λ0 = 2.2 µm: the phase of an OPD `x` is `≈ (2π x / λ0)·⟨λ0/λ⟩`
//! with `⟨λ0/λ⟩` the flux-weighted mean over the channels, 0.9985 for the simulator's six channels
//! 1.98–2.45 µm at equal flux. The identified gains are therefore the gains of the loop as the
//! fringe tracker sees it, ≈ 0.15 % below the OPD gains at λ0 (measured on a simulated 40 s
//! PIEZOTF: gain ratios 0.9988, 0.9992, 0.9984, 0.9992, i.e. the factor within the noise of
//! ≈ 0.07 %). That is the quantity the controller needs.

use crate::config::CoreConfig;
use crate::geometry::{wrap, BASELINES, N_BASE, N_TEL};
use crate::ident::piezo::{bode, minus90_frequency, pure_delay_dit, static_gain, BodePoint};
use crate::instrument::Instrument;
use crate::io::fits::{Column, ColumnData, Table};
use crate::io::recording::time_gaps;
use crate::io::{DprType, FrameBlock, Header, KeyValue, Opdc, Recording};
use crate::rt::{Core, Frame};
use nalgebra::{DMatrix, DVector};
use serde::Serialize;
use std::f64::consts::PI;

/// Default length of the centred moving average removed before the fit (samples).
pub const DEFAULT_HIGHPASS_LEN: usize = 201;
/// Default number of taps per beam.
pub const DEFAULT_ORDER: usize = 5;
/// Default λ0 (µm) converting delay-line metres to radians.
pub const DEFAULT_LAMBDA0_UM: f64 = 2.2;
/// Fewest fitted samples per unknown.
const MIN_ROWS_PER_UNKNOWN: usize = 10;

/// Which actuator a recording excites.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Actuator {
    /// Piezos (DPR TYPE PIEZOTF, command `PIEZO_DL_OFFSET` in V, taps in rad/V).
    Piezo,
    /// VLTI delay lines (DPR TYPE VLTITF, command `VLTI_DL_OFFSET` in m converted to rad at λ0,
    /// taps in rad/rad).
    DelayLine,
}

impl Actuator {
    /// Unit of the taps.
    pub fn tap_unit(self) -> &'static str {
        match self {
            Actuator::Piezo => "rad/V",
            Actuator::DelayLine => "rad/rad",
        }
    }

    /// OPDC column holding the command.
    pub fn column(self) -> &'static str {
        match self {
            Actuator::Piezo => "PIEZO_DL_OFFSET",
            Actuator::DelayLine => "VLTI_DL_OFFSET",
        }
    }
}

/// Parameters of the fit.
#[derive(Debug, Clone, PartialEq)]
pub struct PiezoFitConfig {
    /// Taps per beam (FIR order), delays 1..order DIT.
    pub order: usize,
    /// Length (odd, ≥ 3) of the centred moving average removed from phase and command.
    pub highpass_len: usize,
    /// λ0 (µm) for the delay-line conversion.
    pub lambda0_um: f64,
    /// Sampling rate (Hz); `None`: from `TIME` (checked against `ESO FT RATE`).
    pub rate_hz: Option<f64>,
    /// Step of the Bode table (Hz), from this step up to Nyquist.
    pub bode_step_hz: f64,
}

impl Default for PiezoFitConfig {
    fn default() -> Self {
        PiezoFitConfig {
            order: DEFAULT_ORDER,
            highpass_len: DEFAULT_HIGHPASS_LEN,
            lambda0_um: DEFAULT_LAMBDA0_UM,
            rate_hz: None,
            bode_step_hz: 1.0,
        }
    }
}

/// Why the identification cannot be done.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PiezoFitError {
    /// The recording is not a transfer-function measurement.
    #[error("ESO DPR TYPE is {found}: identify-piezo needs a PIEZOTF or VLTITF recording")]
    WrongType {
        /// What the header says (or "absent").
        found: String,
    },
    /// No OPDC table.
    #[error("the recording has no OPDC table: identify-piezo needs OPDC OPD and {0}")]
    NoOpdc(&'static str),
    /// A required OPDC column is missing.
    #[error("OPDC: column {0} is missing")]
    MissingColumn(&'static str),
    /// Columns of different lengths.
    #[error("OPDC: columns have different lengths ({0})")]
    Inconsistent(String),
    /// Too few samples for the fit.
    #[error("too short: {usable} usable samples after the {highpass_len}-sample high-pass, at least {needed} needed for {unknowns} unknowns ({frames} rows in OPDC)")]
    TooShort {
        /// Rows of OPDC.
        frames: usize,
        /// Samples that entered the fit.
        usable: usize,
        /// Samples needed.
        needed: usize,
        /// Unknowns.
        unknowns: usize,
        /// Moving-average length.
        highpass_len: usize,
    },
    /// A beam's command never changes: its taps are not determined.
    #[error(
        "beam {0}: its command does not vary after the high-pass; its taps cannot be identified"
    )]
    NotExcited(usize),
    /// The normal equations are singular.
    #[error("the normal equations are singular (commands of different beams not independent)")]
    Singular,
    /// An invalid parameter.
    #[error("{0}")]
    Config(String),
    /// The phases cannot be computed from the pixels.
    #[error("phases from the pixels: {0}")]
    Pixels(String),
}

/// The identified model of one beam.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BeamFit {
    /// Beam, 1-based.
    pub beam: usize,
    /// Taps a_1..a_K (rad/V for the piezo, rad/rad for the delay line).
    pub taps: Vec<f64>,
    /// Formal 1σ uncertainty of each tap, `σ_res √diag((AᵀA)⁻¹)` (white residual assumed).
    pub tap_sigma: Vec<f64>,
    /// Static gain `Σ a_k`.
    pub gain: f64,
    /// Formal 1σ uncertainty of the static gain.
    pub gain_sigma: f64,
    /// Tap-weighted pure delay (DIT).
    pub delay_dit: f64,
    /// The same in ms.
    pub delay_ms: f64,
    /// Frequency of the −90° phase (Hz), if reached below Nyquist.
    pub f_minus90_hz: Option<f64>,
    /// RMS of the fit residual over the three baselines of the beam (rad).
    pub residual_rms_rad: f64,
    /// `ESO FT KAL P{t}_RESP{k}` of the header, when present (piezo, order 5).
    pub header_taps: Option<Vec<f64>>,
    /// Identified minus header taps.
    pub taps_minus_header: Option<Vec<f64>>,
    /// Static gain of the header taps.
    pub header_gain: Option<f64>,
    /// −90° frequency of the header taps (Hz).
    pub header_f_minus90_hz: Option<f64>,
}

/// Result of the identification.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PiezoFit {
    /// Actuator identified.
    pub actuator: Actuator,
    /// Unit of the taps.
    pub tap_unit: &'static str,
    /// Sampling rate used (Hz).
    pub rate_hz: f64,
    /// FIR order.
    pub order: usize,
    /// Moving-average length.
    pub highpass_len: usize,
    /// λ0 (µm) of the delay-line conversion.
    pub lambda0_um: f64,
    /// Rows of OPDC.
    pub frames: usize,
    /// Samples per baseline that entered the fit.
    pub samples_used: usize,
    /// Contiguous segments used.
    pub segments: usize,
    /// Per beam.
    pub beams: Vec<BeamFit>,
    /// Residual RMS per baseline (rad), in the order 12, 13, 14, 23, 24, 34.
    pub baseline_residual_rms_rad: [f64; N_BASE],
    /// Residual RMS over all baselines (rad).
    pub residual_rms_rad: f64,
    /// RMS of the high-passed phase over all baselines (rad), for scale.
    pub signal_rms_rad: f64,
}

/// Identify the piezo (PIEZOTF) or delay-line (VLTITF) transfer function from a recording's
/// header and OPDC table (phase from OPDC `OPD`).
pub fn identify(
    header: &Header,
    opdc: Option<&Opdc>,
    cfg: &PiezoFitConfig,
) -> Result<PiezoFit, PiezoFitError> {
    identify_with_phases(header, opdc, None, cfg)
}

/// As [`identify`], with the phase of each OPDC row given by `phases` (e.g. from
/// [`phases_from_pixels`]) instead of OPDC `OPD`; rows without a phase are NaN (they split the
/// fit into segments).
pub fn identify_with_phases(
    header: &Header,
    opdc: Option<&Opdc>,
    phases: Option<&[[f64; N_BASE]]>,
    cfg: &PiezoFitConfig,
) -> Result<PiezoFit, PiezoFitError> {
    let actuator = match header.dpr_type() {
        Some(DprType::Piezotf) => Actuator::Piezo,
        Some(DprType::Vltitf) => Actuator::DelayLine,
        Some(t) => {
            return Err(PiezoFitError::WrongType {
                found: t.to_string(),
            })
        }
        None => {
            return Err(PiezoFitError::WrongType {
                found: header
                    .string("ESO DPR TYPE")
                    .map(|s| format!("{s:?}"))
                    .unwrap_or_else(|| "absent".into()),
            })
        }
    };
    let opdc = opdc.ok_or(PiezoFitError::NoOpdc(actuator.column()))?;
    let opd: Vec<[f64; N_BASE]> = match phases {
        Some(p) => p.to_vec(),
        None => opdc
            .opd
            .as_ref()
            .ok_or(PiezoFitError::MissingColumn("OPD"))?
            .iter()
            .map(|r| r.map(f64::from))
            .collect(),
    };
    let command: Vec<[f64; N_TEL]> = match actuator {
        Actuator::Piezo => opdc
            .piezo_dl_offset
            .as_ref()
            .ok_or(PiezoFitError::MissingColumn("PIEZO_DL_OFFSET"))?
            .iter()
            .map(|r| r.map(f64::from))
            .collect(),
        Actuator::DelayLine => {
            let rad_per_m = 2.0 * PI / (cfg.lambda0_um * 1e-6);
            opdc.vlti_dl_offset
                .as_ref()
                .ok_or(PiezoFitError::MissingColumn("VLTI_DL_OFFSET"))?
                .iter()
                .map(|r| r.map(|x| f64::from(x) * rad_per_m))
                .collect()
        }
    };
    let time = &opdc.time_us;
    if opd.len() != command.len() || (!time.is_empty() && time.len() != opd.len()) {
        return Err(PiezoFitError::Inconsistent(format!(
            "TIME {}, OPD {}, {} {}",
            time.len(),
            opd.len(),
            actuator.column(),
            command.len()
        )));
    }
    let rate_hz = match cfg.rate_hz {
        Some(r) => r,
        None => rate_from_time(time, header)?,
    };
    let mut fit = fit_fir(&opd, &command, time, rate_hz, cfg)?;
    fit.actuator = actuator;
    fit.tap_unit = actuator.tap_unit();
    if actuator == Actuator::Piezo && cfg.order == 5 {
        if let Some(h) = header.piezo_taps() {
            for b in fit.beams.iter_mut() {
                let ht = h[b.beam - 1].to_vec();
                b.taps_minus_header = Some(b.taps.iter().zip(&ht).map(|(a, h)| a - h).collect());
                b.header_gain = Some(static_gain(&ht));
                b.header_f_minus90_hz = minus90_frequency(&ht, rate_hz);
                b.header_taps = Some(ht);
            }
        }
    }
    Ok(fit)
}

/// The phase delay Φ of every frame of `rec`, from its pixels through the core's estimators
/// (an open-loop [`Core`] built on `instrument`, e.g. from a P2VM product), aligned on the OPDC
/// rows by `TIME` (`opdc_time_us`): a row whose TIME has no frame within half a step gets NaN.
pub fn phases_from_pixels(
    rec: &mut dyn Recording,
    instrument: &Instrument,
    mut core_cfg: CoreConfig,
    opdc_time_us: &[i64],
) -> Result<Vec<[f64; N_BASE]>, PiezoFitError> {
    let source = rec.source();
    let pix_err = |m: String| PiezoFitError::Pixels(format!("{source}: {m}"));
    let npix = rec.layout().npix();
    if npix != instrument.npix() {
        return Err(pix_err(format!(
            "{npix} pixels per frame, the P2VM's instrument has {} (layout differs)",
            instrument.npix()
        )));
    }
    core_cfg.state_machine.start_searching = false;
    let mut core = Core::new(core_cfg, instrument).map_err(|e| pix_err(e.to_string()))?;
    let mut times = Vec::with_capacity(rec.n_frames());
    let mut phis = Vec::with_capacity(rec.n_frames());
    let mut block = FrameBlock::default();
    let mut start = 0;
    loop {
        let n = rec
            .read_frames(start, 1024, &mut block)
            .map_err(|e| pix_err(e.to_string()))?;
        if n == 0 {
            break;
        }
        for i in 0..n {
            let tm = core
                .step(&Frame {
                    time_s: block.time_us[i] as f64 * 1e-6,
                    pixels: block.frame(i, npix),
                })
                .map_err(|e| pix_err(format!("frame {}: {e}", start + i)))?;
            times.push(block.time_us[i]);
            phis.push(tm.phi);
        }
        start += n;
    }
    // Align on the OPDC rows (both series increase in time).
    let half_step = {
        let mut s: Vec<i64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        s.sort_unstable();
        s.get(s.len() / 2).copied().unwrap_or(0) / 2
    };
    let mut j = 0;
    Ok(opdc_time_us
        .iter()
        .map(|&t| {
            while j + 1 < times.len() && (times[j + 1] - t).abs() <= (times[j] - t).abs() {
                j += 1;
            }
            match times.get(j) {
                Some(&tf) if (tf - t).abs() <= half_step => phis[j],
                _ => [f64::NAN; N_BASE],
            }
        })
        .collect())
}

/// Sampling rate from the TIME steps (µs): the mean step between the first and last rows when
/// there is no gap, otherwise the median step; `ESO FT RATE` (the period, s) when TIME is absent.
fn rate_from_time(time_us: &[i64], header: &Header) -> Result<f64, PiezoFitError> {
    let header_rate = header.ft_period_s().filter(|p| *p > 0.0).map(|p| 1.0 / p);
    if time_us.len() < 3 {
        return header_rate.ok_or_else(|| {
            PiezoFitError::Config("no TIME and no ESO FT RATE: give the rate (--rate)".into())
        });
    }
    let step_us = if time_gaps(time_us).is_empty() {
        (time_us[time_us.len() - 1] - time_us[0]) as f64 / (time_us.len() - 1) as f64
    } else {
        let mut s: Vec<i64> = time_us.windows(2).map(|w| w[1] - w[0]).collect();
        s.sort_unstable();
        s[s.len() / 2] as f64
    };
    if step_us <= 0.0 {
        return Err(PiezoFitError::Config(
            "TIME does not increase: give the rate (--rate)".into(),
        ));
    }
    Ok(1e6 / step_us)
}

/// Contiguous row ranges: split at TIME gaps and at rows with a non-finite value (dropped).
fn segments(time_us: &[i64], opd: &[[f64; N_BASE]], cmd: &[[f64; N_TEL]]) -> Vec<(usize, usize)> {
    let mut breaks = vec![false; opd.len()];
    for (i, _) in time_gaps(time_us) {
        if i < breaks.len() {
            breaks[i] = true;
        }
    }
    let mut out = vec![];
    let mut start: Option<usize> = None;
    for n in 0..opd.len() {
        let finite = opd[n].iter().all(|x| x.is_finite()) && cmd[n].iter().all(|x| x.is_finite());
        if breaks[n] {
            if let Some(s) = start.take() {
                out.push((s, n));
            }
        }
        if finite {
            start.get_or_insert(n);
        } else if let Some(s) = start.take() {
            out.push((s, n));
        }
    }
    if let Some(s) = start {
        out.push((s, opd.len()));
    }
    out
}

/// `x_n − mean(x_{n−h..=n+h})` for `n` in `h..len−h` (index `n − h` of the result).
fn highpass(x: &[f64], len: usize) -> Vec<f64> {
    let h = len / 2;
    if x.len() < len {
        return vec![];
    }
    let mut prefix = Vec::with_capacity(x.len() + 1);
    prefix.push(0.0);
    let mut acc = 0.0;
    // Subtract the first value first: keeps the prefix sums small (unwrapped phases drift).
    let x0 = x[0];
    for &v in x {
        acc += v - x0;
        prefix.push(acc);
    }
    (h..x.len() - h)
        .map(|n| (x[n] - x0) - (prefix[n + h + 1] - prefix[n - h]) / len as f64)
        .collect()
}

/// Unwrap a wrapped phase series in time.
fn unwrap_series(x: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(x.len());
    let mut prev = match x.first() {
        Some(&v) => v,
        None => return out,
    };
    let mut acc = prev;
    out.push(acc);
    for &v in &x[1..] {
        acc += wrap(v - prev);
        prev = v;
        out.push(acc);
    }
    out
}

/// One high-passed segment: phases per baseline and commands per beam, aligned.
struct Filtered {
    phi: [Vec<f64>; N_BASE],
    u: [Vec<f64>; N_TEL],
}

/// Fit the joint FIR model on wrapped baseline phases `opd` (rad) and per-beam commands `cmd`
/// (V, or rad for delay lines), sampled at `rate_hz`, with `time_us` (may be empty) marking gaps.
/// The actuator is reported as [`Actuator::Piezo`]; header comparisons are left empty
/// ([`identify`] fills them).
pub fn fit_fir(
    opd: &[[f64; N_BASE]],
    cmd: &[[f64; N_TEL]],
    time_us: &[i64],
    rate_hz: f64,
    cfg: &PiezoFitConfig,
) -> Result<PiezoFit, PiezoFitError> {
    let k = cfg.order;
    let len = cfg.highpass_len;
    if !(1..=50).contains(&k) {
        return Err(PiezoFitError::Config(format!(
            "order {k}: between 1 and 50 taps"
        )));
    }
    if len < 3 || len.is_multiple_of(2) {
        return Err(PiezoFitError::Config(format!(
            "high-pass length {len}: an odd number ≥ 3"
        )));
    }
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(PiezoFitError::Config(format!(
            "rate {rate_hz} Hz: must be > 0"
        )));
    }
    if !(cfg.bode_step_hz.is_finite() && cfg.bode_step_hz > 0.0) {
        return Err(PiezoFitError::Config("Bode step must be > 0 Hz".into()));
    }
    if opd.len() != cmd.len() {
        return Err(PiezoFitError::Inconsistent(format!(
            "OPD {}, command {}",
            opd.len(),
            cmd.len()
        )));
    }
    let nu = N_TEL * k;
    let needed = MIN_ROWS_PER_UNKNOWN * nu;
    let time: &[i64] = if time_us.len() == opd.len() {
        time_us
    } else {
        &[]
    };

    // Filter each segment long enough for the moving average and the FIR history.
    let mut filtered = vec![];
    let mut usable = 0;
    for (s, e) in segments(time, opd, cmd) {
        if e - s < len + k + 1 {
            continue;
        }
        let phi = std::array::from_fn(|b| {
            let raw: Vec<f64> = opd[s..e].iter().map(|r| r[b]).collect();
            highpass(&unwrap_series(&raw), len)
        });
        let u = std::array::from_fn(|t| {
            let raw: Vec<f64> = cmd[s..e].iter().map(|r| r[t]).collect();
            highpass(&raw, len)
        });
        let f = Filtered { phi, u };
        usable += f.phi[0].len() - k;
        filtered.push(f);
    }
    if usable < needed {
        return Err(PiezoFitError::TooShort {
            frames: opd.len(),
            usable,
            needed,
            unknowns: nu,
            highpass_len: len,
        });
    }
    for t in 0..N_TEL {
        let var: f64 = filtered
            .iter()
            .flat_map(|f| f.u[t].iter())
            .map(|x| x * x)
            .sum();
        let scale: f64 = filtered
            .iter()
            .flat_map(|f| f.u.iter().flat_map(|v| v.iter()))
            .map(|x| x * x)
            .sum();
        if var.is_nan() || var <= 1e-12 * scale || var == 0.0 {
            return Err(PiezoFitError::NotExcited(t + 1));
        }
    }

    // Normal equations. Unknown index t·K + (k−1): tap k of beam t.
    let mut ata = DMatrix::<f64>::zeros(nu, nu);
    let mut aty = DVector::<f64>::zeros(nu);
    let mut row = vec![0.0; nu];
    let mut signal2 = 0.0;
    for f in &filtered {
        let m = f.phi[0].len();
        for n in k..m {
            for (b, &(i, j)) in BASELINES.iter().enumerate() {
                row.iter_mut().for_each(|x| *x = 0.0);
                for lag in 1..=k {
                    row[j * k + lag - 1] += f.u[j][n - lag];
                    row[i * k + lag - 1] -= f.u[i][n - lag];
                }
                let y = f.phi[b][n];
                signal2 += y * y;
                // Only the two beams' blocks are non-zero.
                for &p in &[i, j] {
                    for a in 0..k {
                        let ra = row[p * k + a];
                        aty[p * k + a] += ra * y;
                        for &q in &[i, j] {
                            for c in 0..k {
                                ata[(p * k + a, q * k + c)] += ra * row[q * k + c];
                            }
                        }
                    }
                }
            }
        }
    }
    let (x, inverse) = match ata.clone().cholesky() {
        Some(ch) => (ch.solve(&aty), ch.inverse()),
        None => {
            let lu = ata.lu();
            let x = lu.solve(&aty).ok_or(PiezoFitError::Singular)?;
            (x, lu.try_inverse().ok_or(PiezoFitError::Singular)?)
        }
    };
    if x.iter().any(|v| !v.is_finite()) {
        return Err(PiezoFitError::Singular);
    }
    let taps: Vec<Vec<f64>> = (0..N_TEL)
        .map(|t| x.as_slice()[t * k..(t + 1) * k].to_vec())
        .collect();

    // Residuals.
    let mut res2 = [0.0; N_BASE];
    let mut count = 0usize;
    for f in &filtered {
        let m = f.phi[0].len();
        for n in k..m {
            for (b, &(i, j)) in BASELINES.iter().enumerate() {
                let model: f64 = (1..=k)
                    .map(|lag| {
                        taps[j][lag - 1] * f.u[j][n - lag] - taps[i][lag - 1] * f.u[i][n - lag]
                    })
                    .sum();
                let r = f.phi[b][n] - model;
                res2[b] += r * r;
            }
            count += 1;
        }
    }
    let baseline_rms = res2.map(|s| (s / count as f64).sqrt());
    let residual_rms = (res2.iter().sum::<f64>() / (count * N_BASE) as f64).sqrt();
    let beams = (0..N_TEL)
        .map(|t| {
            let tp = &taps[t];
            let own: f64 = BASELINES
                .iter()
                .enumerate()
                .filter(|(_, &(i, j))| i == t || j == t)
                .map(|(b, _)| res2[b])
                .sum();
            let gain = static_gain(tp);
            let delay = pure_delay_dit(tp);
            // σ² (AᵀA)⁻¹ with σ² the residual variance per baseline sample.
            let var = residual_rms * residual_rms;
            let tap_sigma = (0..k)
                .map(|a| (var * inverse[(t * k + a, t * k + a)]).max(0.0).sqrt())
                .collect();
            let gain_sigma = (var
                * (0..k)
                    .flat_map(|a| (0..k).map(move |c| (a, c)))
                    .map(|(a, c)| inverse[(t * k + a, t * k + c)])
                    .sum::<f64>())
            .max(0.0)
            .sqrt();
            BeamFit {
                beam: t + 1,
                taps: tp.clone(),
                tap_sigma,
                gain,
                gain_sigma,
                delay_dit: delay,
                delay_ms: 1e3 * delay / rate_hz,
                f_minus90_hz: minus90_frequency(tp, rate_hz),
                residual_rms_rad: (own / (3 * count) as f64).sqrt(),
                header_taps: None,
                taps_minus_header: None,
                header_gain: None,
                header_f_minus90_hz: None,
            }
        })
        .collect();
    Ok(PiezoFit {
        actuator: Actuator::Piezo,
        tap_unit: Actuator::Piezo.tap_unit(),
        rate_hz,
        order: k,
        highpass_len: len,
        lambda0_um: cfg.lambda0_um,
        frames: opd.len(),
        samples_used: count,
        segments: filtered.len(),
        beams,
        baseline_residual_rms_rad: baseline_rms,
        residual_rms_rad: residual_rms,
        signal_rms_rad: (signal2 / (count * N_BASE) as f64).sqrt(),
    })
}

/// Bode table of each beam's identified FIR: frequencies `step, 2·step, …` up to Nyquist.
/// Returns the frequencies and, per beam, its points.
pub fn bode_tables(fit: &PiezoFit, step_hz: f64) -> (Vec<f64>, Vec<Vec<BodePoint>>) {
    let nyq = 0.5 * fit.rate_hz;
    let n = (nyq / step_hz).floor() as usize;
    let freqs: Vec<f64> = (1..=n).map(|i| i as f64 * step_hz).collect();
    let per_beam = fit
        .beams
        .iter()
        .map(|b| bode(&b.taps, fit.rate_hz, &freqs))
        .collect();
    (freqs, per_beam)
}

fn f64_col(name: &str, unit: &str, values: Vec<f64>, repeat: usize) -> Column {
    Column::new(name, unit, ColumnData::F64 { values, repeat })
}

/// The product's binary tables: `PIEZO_FIT` (one row per beam: BEAM, TAPS, GAIN, DELAY_DIT,
/// DELAY_MS, F_MINUS90_HZ (NaN when not reached), RESIDUAL_RMS, and HEADER_TAPS, HEADER_GAIN,
/// TAPS_MINUS_HEADER when the header has taps) and `BODE` (FREQ, and per beam MAGNITUDE,
/// GAIN_DB, PHASE_DEG as 4-vectors).
pub fn product_tables(fit: &PiezoFit, bode_step_hz: f64) -> Vec<Table> {
    let k = fit.order;
    let unit = fit.tap_unit;
    let nan = f64::NAN;
    let mut t = Table::new("PIEZO_FIT")
        .with_column(Column::new(
            "BEAM",
            "",
            ColumnData::I32 {
                values: fit.beams.iter().map(|b| b.beam as i32).collect(),
                repeat: 1,
            },
        ))
        .with_column(f64_col(
            "TAPS",
            unit,
            fit.beams.iter().flat_map(|b| b.taps.clone()).collect(),
            k,
        ))
        .with_column(f64_col(
            "GAIN",
            unit,
            fit.beams.iter().map(|b| b.gain).collect(),
            1,
        ))
        .with_column(f64_col(
            "DELAY_DIT",
            "DIT",
            fit.beams.iter().map(|b| b.delay_dit).collect(),
            1,
        ))
        .with_column(f64_col(
            "DELAY_MS",
            "ms",
            fit.beams.iter().map(|b| b.delay_ms).collect(),
            1,
        ))
        .with_column(f64_col(
            "F_MINUS90_HZ",
            "Hz",
            fit.beams
                .iter()
                .map(|b| b.f_minus90_hz.unwrap_or(nan))
                .collect(),
            1,
        ))
        .with_column(f64_col(
            "RESIDUAL_RMS",
            "rad",
            fit.beams.iter().map(|b| b.residual_rms_rad).collect(),
            1,
        ));
    if fit.beams.iter().all(|b| b.header_taps.is_some()) {
        let h = |f: &dyn Fn(&BeamFit) -> Vec<f64>| fit.beams.iter().flat_map(f).collect();
        t = t
            .with_column(f64_col(
                "HEADER_TAPS",
                unit,
                h(&|b| b.header_taps.clone().unwrap_or_default()),
                k,
            ))
            .with_column(f64_col(
                "TAPS_MINUS_HEADER",
                unit,
                h(&|b| b.taps_minus_header.clone().unwrap_or_default()),
                k,
            ))
            .with_column(f64_col(
                "HEADER_GAIN",
                unit,
                h(&|b| vec![b.header_gain.unwrap_or(nan)]),
                1,
            ))
            .with_column(f64_col(
                "HEADER_F_MINUS90_HZ",
                "Hz",
                h(&|b| vec![b.header_f_minus90_hz.unwrap_or(nan)]),
                1,
            ));
    }
    let actuator = match fit.actuator {
        Actuator::Piezo => "PIEZO",
        Actuator::DelayLine => "DELAY_LINE",
    };
    t.set_keyword(
        "ACTUATOR",
        KeyValue::Str(actuator.into()),
        "identified actuator",
    );
    t.set_keyword("TAPUNIT", KeyValue::Str(unit.into()), "unit of the taps");
    t.set_keyword("RATE", KeyValue::Float(fit.rate_hz), "[Hz] sampling rate");
    t.set_keyword(
        "ORDER",
        KeyValue::Int(k as i64),
        "taps per beam, delays 1..ORDER DIT",
    );
    t.set_keyword(
        "HPLEN",
        KeyValue::Int(fit.highpass_len as i64),
        "moving-average length removed",
    );
    t.set_keyword(
        "LAMBDA0",
        KeyValue::Float(fit.lambda0_um),
        "[um] delay-line conversion wavelength",
    );
    t.set_keyword(
        "NSAMPLE",
        KeyValue::Int(fit.samples_used as i64),
        "samples fitted",
    );
    t.set_keyword(
        "RESRMS",
        KeyValue::Float(fit.residual_rms_rad),
        "[rad] residual RMS, all baselines",
    );
    for (b, name) in crate::geometry::BASELINE_NAMES.iter().enumerate() {
        t.set_keyword(
            &format!("RESRMS{name}"),
            KeyValue::Float(fit.baseline_residual_rms_rad[b]),
            &format!("[rad] residual RMS, baseline {name}"),
        );
    }

    let (freqs, per_beam) = bode_tables(fit, bode_step_hz);
    let nf = freqs.len();
    let gather = |f: &dyn Fn(&BodePoint) -> f64| -> Vec<f64> {
        (0..nf)
            .flat_map(|i| per_beam.iter().map(move |b| (i, b)))
            .map(|(i, b)| f(&b[i]))
            .collect()
    };
    let nb = fit.beams.len();
    let mut bode_t = Table::new("BODE")
        .with_column(f64_col("FREQ", "Hz", freqs.clone(), 1))
        .with_column(f64_col("MAGNITUDE", unit, gather(&|p| p.magnitude), nb))
        .with_column(f64_col("GAIN_DB", "dB", gather(&|p| p.gain_db), nb))
        .with_column(f64_col("PHASE_DEG", "deg", gather(&|p| p.phase_deg), nb));
    bode_t.set_keyword("RATE", KeyValue::Float(fit.rate_hz), "[Hz] sampling rate");
    vec![t, bode_t]
}

/// Keywords for the product's primary header: the identified taps as
/// `ESO QC FT KAL P{t}_RESP{k}` (piezo) or `ESO QC FT DL P{t}_RESP{k}` (delay line), gains,
/// −90° frequencies and the residual.
pub fn product_keywords(fit: &PiezoFit, header: &mut Header) {
    let tag = match fit.actuator {
        Actuator::Piezo => "KAL",
        Actuator::DelayLine => "DL",
    };
    for b in &fit.beams {
        for (k, a) in b.taps.iter().enumerate() {
            header.set(
                &format!("ESO QC FT {tag} P{}_RESP{}", b.beam, k + 1),
                KeyValue::Float(*a),
                &format!("[{}] identified tap", fit.tap_unit),
            );
        }
        header.set(
            &format!("ESO QC FT {tag} P{}_GAIN", b.beam),
            KeyValue::Float(b.gain),
            &format!("[{}] static gain", fit.tap_unit),
        );
        if let Some(f) = b.f_minus90_hz {
            header.set(
                &format!("ESO QC FT {tag} P{}_F90", b.beam),
                KeyValue::Float(f),
                "[Hz] -90 deg frequency",
            );
        }
    }
    header.set(
        "ESO QC FT RESRMS",
        KeyValue::Float(fit.residual_rms_rad),
        "[rad] fit residual RMS",
    );
}

/// The piezo taps (rad/V, 5 per beam) of a `PIEZO_FIT` product (`identify-piezo -o`), for the
/// core's actuator model and the POL reconstruction.
///
/// # Errors
/// Missing table or column, taps in another unit (a delay-line fit), an order other than 5,
/// a beam missing, non-positive static gain, naming the file.
pub fn load_piezo(path: &std::path::Path) -> Result<[[f64; 5]; N_TEL], crate::io::IoError> {
    use crate::io::IoError;
    let t = crate::io::fits::read_table(path, "PIEZO_FIT")?;
    let missing = |c: &str| IoError::content(path, "PIEZO_FIT", Some(c), "missing column");
    let beams = t.f64_values("BEAM").ok_or_else(|| missing("BEAM"))?.0;
    let taps_col = t.column("TAPS").ok_or_else(|| missing("TAPS"))?;
    if taps_col.unit.trim() != "rad/V" {
        return Err(IoError::content(
            path,
            "PIEZO_FIT",
            Some("TAPS"),
            format!(
                "taps in {:?}: a piezo model (rad/V, from a PIEZOTF) is needed, not a delay-line fit",
                taps_col.unit
            ),
        ));
    }
    let (taps, k) = t.f64_values("TAPS").ok_or_else(|| missing("TAPS"))?;
    if k != 5 {
        return Err(IoError::content(
            path,
            "PIEZO_FIT",
            Some("TAPS"),
            format!("{k} taps per beam; the core's piezo model has 5 (Table \"tb:gain\")"),
        ));
    }
    let mut out = [[0.0; 5]; N_TEL];
    let mut seen = [false; N_TEL];
    for (row, &beam) in beams.iter().enumerate() {
        let b = beam as usize;
        if !(1..=N_TEL).contains(&b) || beam.fract() != 0.0 {
            return Err(IoError::content(
                path,
                "PIEZO_FIT",
                Some("BEAM"),
                format!("row {}: beam {beam} (1..4 expected)", row + 1),
            ));
        }
        out[b - 1].copy_from_slice(&taps[row * 5..row * 5 + 5]);
        seen[b - 1] = true;
    }
    for t in 0..N_TEL {
        let g: f64 = out[t].iter().sum();
        if !seen[t] {
            return Err(IoError::content(
                path,
                "PIEZO_FIT",
                Some("BEAM"),
                format!(
                    "no row for beam {} (a piezo product for other telescopes?)",
                    t + 1
                ),
            ));
        }
        if !(g.is_finite() && g > 0.0) {
            return Err(IoError::content(
                path,
                "PIEZO_FIT",
                Some("TAPS"),
                format!("beam {}: static gain {g} rad/V (must be positive)", t + 1),
            ));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A piezo product made for other beams (a missing beam, a beam outside 1..4), a delay-line
    /// fit, or a non-positive gain: errors naming the file, `PIEZO_FIT` and the column; a
    /// product of the four beams in any row order loads.
    #[test]
    fn load_piezo_refuses_products_for_other_beams() {
        use crate::io::fits::{write_tables, Column, ColumnData, Table};
        let dir = std::env::temp_dir().join(format!("gft-loadpiezo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, beams: &[i32], unit: &str, gain: f64| {
            let path = dir.join(name);
            let taps: Vec<f64> = beams
                .iter()
                .flat_map(|&b| [0.0, gain * b as f64, 0.0, 0.0, 0.0])
                .collect();
            let t = Table::new("PIEZO_FIT")
                .with_column(Column::new(
                    "BEAM",
                    "",
                    ColumnData::I32 {
                        values: beams.to_vec(),
                        repeat: 1,
                    },
                ))
                .with_column(Column::new(
                    "TAPS",
                    unit,
                    ColumnData::F64 {
                        values: taps,
                        repeat: 5,
                    },
                ));
            write_tables(&path, &crate::io::Header::default(), &[t], true).unwrap();
            path
        };
        let ok = load_piezo(&write("ok.fits", &[4, 2, 3, 1], "rad/V", 5.0)).unwrap();
        assert_eq!(ok[3][1], 20.0);
        assert_eq!(ok[0][1], 5.0);
        let text = |p: std::path::PathBuf| load_piezo(&p).unwrap_err().to_string();
        for (name, beams, unit, gain, what) in [
            (
                "three.fits",
                &[1, 2, 3][..],
                "rad/V",
                5.0,
                "no row for beam 4",
            ),
            ("five.fits", &[1, 2, 3, 5][..], "rad/V", 5.0, "beam 5"),
            ("dl.fits", &[1, 2, 3, 4][..], "rad/m", 5.0, "rad/m"),
            (
                "neg.fits",
                &[1, 2, 3, 4][..],
                "rad/V",
                -5.0,
                "must be positive",
            ),
        ] {
            let m = text(write(name, beams, unit, gain));
            assert!(
                m.contains(name) && m.contains("PIEZO_FIT") && m.contains(what),
                "{m}"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
    use crate::config::TABLE_GAIN_TAPS;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// Noisy wrapped phases from known taps and random commands: the taps come back.
    #[test]
    fn recovers_taps_from_synthetic_series() {
        let n = 6000;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let cmd: Vec<[f64; 4]> = (0..n)
            .map(|_| std::array::from_fn(|_| 0.1 * rng.random::<f64>()))
            .collect();
        let mut opd = vec![[0.0; 6]; n];
        for m in 5..n {
            let p: [f64; 4] = std::array::from_fn(|t| {
                (1..=5)
                    .map(|k| TABLE_GAIN_TAPS[t][k - 1] * cmd[m - k][t])
                    .sum::<f64>()
                    + 0.3 * (m as f64 * 1e-3).sin() * t as f64
            });
            for (b, &(i, j)) in BASELINES.iter().enumerate() {
                let noise: f64 = rng.sample(StandardNormal);
                opd[m][b] = wrap(p[j] - p[i] + 0.05 * noise + 1.0);
            }
        }
        let fit = fit_fir(&opd, &cmd, &[], 909.0, &PiezoFitConfig::default()).unwrap();
        for (t, b) in fit.beams.iter().enumerate() {
            for k in 0..5 {
                assert!(
                    (b.taps[k] - TABLE_GAIN_TAPS[t][k]).abs() < 0.05,
                    "beam {} tap {}: {}",
                    t + 1,
                    k + 1,
                    b.taps[k]
                );
            }
        }
        assert!((fit.residual_rms_rad - 0.05).abs() < 0.005);
    }

    #[test]
    fn highpass_and_unwrap() {
        let x: Vec<f64> = (0..50).map(|i| 2.0 * i as f64 + 5.0).collect();
        // A line is its own centred average.
        assert!(highpass(&x, 11).iter().all(|v| v.abs() < 1e-9));
        assert_eq!(highpass(&x, 11).len(), 40);
        let ramp: Vec<f64> = (0..100).map(|i| 0.5 * i as f64).collect();
        let w: Vec<f64> = ramp.iter().map(|&v| wrap(v)).collect();
        let u = unwrap_series(&w);
        for (a, b) in u.iter().zip(&ramp) {
            assert!((a - b).abs() < 1e-9);
        }
    }

    #[test]
    fn bad_parameters_and_short_input() {
        let cmd = vec![[0.0; 4]; 100];
        let opd = vec![[0.0; 6]; 100];
        let e = fit_fir(&opd, &cmd, &[], 909.0, &PiezoFitConfig::default()).unwrap_err();
        assert!(matches!(e, PiezoFitError::TooShort { .. }), "{e}");
        let cfg = PiezoFitConfig {
            highpass_len: 200,
            ..Default::default()
        };
        assert!(matches!(
            fit_fir(&opd, &cmd, &[], 909.0, &cfg),
            Err(PiezoFitError::Config(_))
        ));
        let cmd = vec![[0.0; 4]; 3000];
        let opd = vec![[0.0; 6]; 3000];
        assert_eq!(
            fit_fir(&opd, &cmd, &[], 909.0, &PiezoFitConfig::default()).unwrap_err(),
            PiezoFitError::NotExcited(1)
        );
    }
}
