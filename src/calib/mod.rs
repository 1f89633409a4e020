//! Calibration of the V2PM and P2VM from a calibration set (DESIGN.md §5 "Calibration set",
//! paper Sect. "sec:estim", Eqs. "V2PMEq" and "eq:P2VM").
//!
//! Input: one DARK, four one-beam FLATs, six two-beam P2VM scans, optionally a WAVE, in any order;
//! each file's role comes from `ESO DPR TYPE` and the beam shutters `ESO INS SHUT11..14 ST`.
//!
//! 1. Dark: per-pixel mean and standard deviation over the frames; bad pixels are the
//!    non-finite, the dead (σ = 0), the noisy (σ > 5 × median σ) and the hot ones (mean further
//!    than 10 robust σ from the median dark).
//! 2. Flats: mean dark-subtracted spectrum per output, in e⁻ (ADU / gain, nx pixels summed);
//!    the transmission of beam t is normalised per channel so that its 12 outputs sum to 1
//!    (the absolute scale is degenerate with the flux and is not observable).
//! 3. Pairs: each output, per channel, is fitted by linear least squares to
//!    `q = c₀ + a sin φ + b cos φ`, `φ = (λ0/λ)·Φ`, with `Φ` (rad at λ0 = 2.2 µm) the phase the
//!    piezos imposed: `Φ_n = Σ_k a_jk V_j,n−k − Σ_k a_ik V_i,n−k` from the recorded
//!    `PIEZO_DL_OFFSET` volts and the header taps `ESO FT KAL P{t}_RESP{k}` (the FIR lag of ≈ 3.7
//!    DIT included; sign chain OPD = P_j − P_i). Then `q = c₀ + A cos(Φ − φ_r)` gives the
//!    output's phase `φ_r = atan2(a, b)` and amplitude `A`; phases are taken relative to output
//!    A of the baseline; the pair's own fluxes `F_i, F_j` come from the constant terms of the 24
//!    outputs and the flat transmissions; `COHERENCE = A/√(F_i F_j)` `= 2√(T_i T_j)·C`.
//! 4. V2PM `[T | coh·cos φ | coh·sin φ]` per channel and polarization, P2VM by SVD
//!    ([`pseudo_inverse`]), quality figures.
//!
//! 5. With a WAVE (four beams scanning, commands recorded): the coherent fluxes through the
//!    A-referenced P2VM, de-rotated by the commanded phases, give each baseline's output-A phase
//!    θ_b per channel; subtracting it from the baseline's output phases makes them absolute.
//!
//! 6. Scans without recorded commands (DESIGN.md §10): the ellipse method. Per frame and
//!    channel, `X = C − A`, `Y = D − B` of the pair's outputs trace an ellipse as the OPD scans;
//!    a least-squares conic (`ellipse_angles`: centre, axes, tilt) maps it onto the unit
//!    circle, whose angle, unwrapped in time and scaled by `λ_k/λ0`, is `±Φ + const`; the
//!    channels' signs are aligned by correlation and averaged into `Φ` per frame, and step 3
//!    proceeds with it. The offset is irrelevant (phases relative to A); the sign comes from
//!    the WAVE (recorded commands required): its outputs, fitted against the commanded OPD
//!    `P_j − P_i`, give the phases relative to A that the pair's must match — the wrong sign
//!    mirrors them (B ↔ D). With neither commands nor WAVE the caller gets a clear error.

pub mod product;

pub use product::{load_p2vm, write_p2vm, OutputCoefficients, P2vmProduct};

use crate::geometry::{BASELINES, N_BASE, N_TEL};
use crate::instrument::{pseudo_inverse, Instrument, P2vm, N_OUT};
use crate::io::fits::read_dark_map;
use crate::io::{open_recording, DprType, FrameBlock, Header, IoError, Layout, Recording};
use nalgebra::{Matrix3, Vector3};
use serde::Serialize;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

/// An error of the calibration; the message names the file at fault.
#[derive(Debug, thiserror::Error)]
pub enum CalibError {
    /// Reading or writing failed.
    #[error(transparent)]
    Io(#[from] IoError),
    /// A file of the set is not usable (role, consistency, content).
    #[error("{file}: {message}")]
    Input {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The set as a whole is incomplete or ambiguous.
    #[error("calibration set: {0}")]
    Set(String),
    /// A numerical failure.
    #[error("{0}")]
    Numeric(String),
}

fn input(file: &Path, message: impl Into<String>) -> CalibError {
    CalibError::Input {
        file: file.to_path_buf(),
        message: message.into(),
    }
}

/// The role of a file in the calibration set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Role {
    /// Detector dark.
    Dark,
    /// One-beam flat of beam 1..4.
    Flat(usize),
    /// Two-beam scan of pair (i, j), 1-based, i < j.
    Pair(usize, usize),
    /// Four-beam WAVE.
    Wave,
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Role::Dark => write!(f, "DARK"),
            Role::Flat(b) => write!(f, "FLAT beam {b}"),
            Role::Pair(i, j) => write!(f, "P2VM pair {i}{j}"),
            Role::Wave => write!(f, "WAVE"),
        }
    }
}

/// The role of an exposure from its header (`ESO DPR TYPE`, `ESO INS SHUT11..14 ST`).
pub fn classify(header: &Header) -> Result<Role, String> {
    let raw = header
        .string("ESO DPR TYPE")
        .unwrap_or("")
        .trim()
        .to_string();
    // A calibration product: an ESO dark map (ESO PRO CATG = DARK, no DPR TYPE).
    if raw.is_empty()
        && header
            .string("ESO PRO CATG")
            .is_some_and(|c| c.trim().eq_ignore_ascii_case("DARK"))
    {
        return Ok(Role::Dark);
    }
    let ty = header
        .dpr_type()
        .ok_or_else(|| format!("ESO DPR TYPE = {raw:?} is not a calibration type"))?;
    let shut = header.shutters();
    let open: Vec<usize> = (0..N_TEL)
        .filter(|&t| shut[t] == Some(true))
        .map(|t| t + 1)
        .collect();
    let need_shutters = || {
        if shut.iter().any(Option::is_none) {
            Err("ESO INS SHUT11..14 ST missing: cannot tell which beams were open".to_string())
        } else {
            Ok(())
        }
    };
    match ty {
        DprType::Dark => Ok(Role::Dark),
        DprType::Flat => {
            need_shutters()?;
            match open.as_slice() {
                [b] => Ok(Role::Flat(*b)),
                _ => Err(format!(
                    "FLAT with shutters {open:?} open: a one-beam flat has exactly one"
                )),
            }
        }
        DprType::P2vm => {
            need_shutters()?;
            match open.as_slice() {
                [i, j] => Ok(Role::Pair(*i, *j)),
                _ => Err(format!(
                    "P2VM with shutters {open:?} open: a two-beam scan has exactly two"
                )),
            }
        }
        DprType::Wave => Ok(Role::Wave),
        other => Err(format!(
            "ESO DPR TYPE = {other} is not part of a calibration set (DARK, FLAT, P2VM, WAVE)"
        )),
    }
}

/// Options of [`calibrate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibOptions {
    /// λ0 of the controller's radians (µm).
    pub lambda0_um: f64,
    /// Detector gain (ADU/e⁻); `None`: `ESO INS DET3 GAIN` of the files.
    pub gain: Option<f64>,
}

impl Default for CalibOptions {
    fn default() -> Self {
        CalibOptions {
            lambda0_um: 2.2,
            gain: None,
        }
    }
}

/// Fit quality of one pair.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairQuality {
    /// Pair, 1-based.
    pub pair: (usize, usize),
    /// File.
    pub file: PathBuf,
    /// Frames used.
    pub frames: usize,
    /// Mean reduced χ² of the fits of the pair's 4 outputs over channels (noise model
    /// σ_dark² + photon noise with F² = 1: ≈ F² expected).
    pub chi2_reduced: f64,
    /// Mean instrumental contrast C of the pair's outputs.
    pub contrast: f64,
    /// Beam fluxes of the scan relative to the flats' (lamp stability).
    pub flux_ratio: [f64; 2],
}

/// Quality figures of a calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibQuality {
    /// Condition number per channel and polarization.
    pub condition_number: Vec<f64>,
    /// Singular values below 0.1 of the largest, per channel and polarization (warnings).
    pub weak_singular_values: Vec<usize>,
    /// Max over channels and baselines of `|Σ_r coh_r e^{iφ_r}| / Σ_r coh_r` (flux
    /// conservation: the coherent terms cancel in the sum of the outputs).
    pub flux_conservation: f64,
    /// Per pair.
    pub pairs: Vec<PairQuality>,
    /// Bad pixels found in the dark.
    pub bad_pixels: usize,
    /// Mean COHERENCE/(T_i + T_j) (the ESO QC).
    pub coherence_avg: f64,
    /// WAVE phase reference θ (rad) per channel/polarization and baseline, when applied.
    pub wave_offsets: Option<Vec<[f64; N_BASE]>>,
    /// Notes (what was not done, warnings).
    pub notes: Vec<String>,
}

/// The result of [`calibrate`].
#[derive(Debug, Clone)]
pub struct Calibration {
    /// The product (coefficients, layout, dark).
    pub product: P2vmProduct,
    /// The instrument for the core.
    pub instrument: Instrument,
    /// P2VM per channel and polarization.
    pub p2vm: Vec<P2vm>,
    /// Quality.
    pub quality: CalibQuality,
    /// Files and their roles.
    pub files: Vec<(PathBuf, Role)>,
    /// A base for the product's header (the reference scan's, without DPR and shutter keywords).
    pub header: Header,
}

fn find(files: &[Opened], role: Role) -> Option<usize> {
    files.iter().position(|o| o.role == role)
}

struct Opened {
    path: PathBuf,
    role: Role,
    rec: Box<dyn Recording>,
}

fn same_layout(a: &Layout, b: &Layout) -> Result<(), String> {
    if a.nx != b.nx {
        return Err(format!("{} pixels per output, expected {}", b.nx, a.nx));
    }
    if a.polarization != b.polarization {
        return Err(format!(
            "{:?} polarization, expected {:?}",
            b.polarization, a.polarization
        ));
    }
    let na: Vec<&str> = a.regions.iter().map(|r| r.regname.trim()).collect();
    let nb: Vec<&str> = b.regions.iter().map(|r| r.regname.trim()).collect();
    if na != nb {
        return Err("IMAGING_DETECTOR_FT regions differ (names or order)".into());
    }
    if a.wavelengths_m.len() != b.wavelengths_m.len() {
        return Err(format!(
            "OI_WAVELENGTH: {} channels, expected {}",
            b.wavelengths_m.len(),
            a.wavelengths_m.len()
        ));
    }
    if b.wavelengths_m.iter().all(|w| w.is_finite()) {
        for (k, (x, y)) in a.wavelengths_m.iter().zip(&b.wavelengths_m).enumerate() {
            if ((x - y) / x).abs() > 1e-5 {
                return Err(format!(
                    "OI_WAVELENGTH EFF_WAVE channel {k}: {y:e} m, expected {x:e} m (inconsistent wavelengths)"
                ));
            }
        }
    }
    Ok(())
}

/// Frames read per block.
const BLOCK: usize = 1024;

/// Visit the frames of `rec` whose TIME has an OPDC row preceded by five commands, with the
/// pistons the piezos gave them: `Φ_t = Σ_k a_{t,k} V_{t,n−k}` (rad at λ0, the FIR of Table
/// "tb:gain" through the header taps). Returns the number of frames visited.
fn for_each_commanded_frame(
    rec: &mut dyn Recording,
    otime: &[i64],
    volts: &[[f32; N_TEL]],
    taps: &[[f64; 5]; N_TEL],
    block: &mut FrameBlock,
    mut visit: impl FnMut(&[f32], &[f64; N_TEL]),
) -> Result<usize, CalibError> {
    let npix = rec.layout().npix();
    let mut used = 0;
    let mut k0 = 0;
    let mut cursor = 0usize;
    while rec.read_frames(k0, BLOCK, block)? > 0 {
        for i in 0..block.len() {
            let t = block.time_us[i];
            while cursor < otime.len() && otime[cursor] < t {
                cursor += 1;
            }
            if cursor >= otime.len() || otime[cursor] != t || cursor < 5 {
                continue;
            }
            let mut piston = [0.0; N_TEL];
            for (tt, pt) in piston.iter_mut().enumerate() {
                for kk in 0..5 {
                    *pt += taps[tt][kk] * volts[cursor - 1 - kk][tt] as f64;
                }
            }
            visit(block.frame(i, npix), &piston);
            used += 1;
        }
        k0 += block.len();
    }
    Ok(used)
}

/// Output values (e⁻, nx pixels summed, bad ones replaced by the mean of the good) of one frame.
fn outputs_e(frame: &[f32], dark: &[f64], bad: &[bool], gain: f64, nx: usize, out: &mut [f64]) {
    for (o, px) in out.iter_mut().enumerate() {
        let first = o * nx;
        let mut s = 0.0;
        let mut n = 0;
        for k in first..first + nx {
            if !bad[k] {
                s += (frame[k] as f64 - dark[k]) / gain;
                n += 1;
            }
        }
        *px = if n > 0 { s * nx as f64 / n as f64 } else { 0.0 };
    }
}

/// Per-pixel mean and standard deviation (ADU) of the frames of a DARK (or SKY) exposure,
/// streamed block by block.
///
/// # Errors
/// Reading errors; fewer than 2 frames.
pub fn dark_statistics(rec: &mut dyn Recording) -> Result<(Vec<f64>, Vec<f64>), CalibError> {
    let npix = rec.layout().npix();
    let n = rec.n_frames();
    if n < 2 {
        return Err(CalibError::Input {
            file: rec.source().into(),
            message: format!("DARK with {n} frame(s): at least 2 are needed for σ"),
        });
    }
    let mut block = FrameBlock::default();
    let mut s1 = vec![0.0f64; npix];
    let mut s2 = vec![0.0f64; npix];
    // Shift by the first frame for a stable variance.
    let mut shift = vec![0.0f64; npix];
    let mut k = 0;
    while rec.read_frames(k, BLOCK, &mut block)? > 0 {
        for i in 0..block.len() {
            let f = block.frame(i, npix);
            if k + i == 0 {
                for p in 0..npix {
                    shift[p] = f[p] as f64;
                }
            }
            for p in 0..npix {
                let x = f[p] as f64 - shift[p];
                s1[p] += x;
                s2[p] += x * x;
            }
        }
        k += block.len();
    }
    let nf = k as f64;
    let mean: Vec<f64> = (0..npix).map(|p| shift[p] + s1[p] / nf).collect();
    let sigma: Vec<f64> = (0..npix)
        .map(|p| ((s2[p] - s1[p] * s1[p] / nf) / (nf - 1.0)).max(0.0).sqrt())
        .collect();
    Ok((mean, sigma))
}

/// A dark for `replay --dark`: an ESO dark map (mean and σ as they are, DESIGN.md §10) or a
/// DARK/SKY exposure (per-pixel mean and σ of its frames). Returns (mean, σ, layout).
///
/// # Errors
/// Unreadable file, a recording that is neither a dark map nor a DARK/SKY exposure.
pub fn load_dark(path: &Path) -> Result<(Vec<f64>, Vec<f64>, crate::io::Layout), CalibError> {
    let mut rec = crate::io::open_recording(path, None)?;
    if rec.n_frames() == 1 && rec.header().dpr_type().is_none() {
        return Ok(read_dark_map(path)?);
    }
    match rec.header().dpr_type() {
        Some(crate::io::DprType::Dark) | Some(crate::io::DprType::Sky) => {}
        other => {
            return Err(input(
                path,
                format!(
                    "DPR TYPE {}: a dark is a DARK or SKY exposure or an ESO dark map",
                    other.map_or("(none)", |t| t.as_str())
                ),
            ))
        }
    }
    let (m, s) = dark_statistics(rec.as_mut())?;
    Ok((m, s, rec.layout().clone()))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Run the calibration over `paths` (any order).
pub fn calibrate(paths: &[PathBuf], opts: &CalibOptions) -> Result<Calibration, CalibError> {
    let mut recs = Vec::with_capacity(paths.len());
    for p in paths {
        recs.push((p.clone(), open_recording(p, None)?));
    }
    calibrate_recordings(recs, opts)
}

/// Run the calibration over opened exposures (any order), each named by `label` in errors and
/// in [`Calibration::files`] (a file name, or a night log's exposure as
/// [`crate::io::ExposureSource`] displays it).
pub fn calibrate_recordings(
    recordings: Vec<(PathBuf, Box<dyn Recording>)>,
    opts: &CalibOptions,
) -> Result<Calibration, CalibError> {
    // Roles.
    let mut files: Vec<Opened> = Vec::new();
    for (p, rec) in recordings {
        let p = &p;
        let role = classify(rec.header()).map_err(|m| input(p, m))?;
        if let Some(o) = files.iter().find(|o| o.role == role) {
            return Err(input(
                p,
                format!("{role} appears twice (also {})", o.path.display()),
            ));
        }
        files.push(Opened {
            path: p.clone(),
            role,
            rec,
        });
    }
    let mut missing = vec![];
    if find(&files, Role::Dark).is_none() {
        missing.push("DARK".to_string());
    }
    for b in 1..=N_TEL {
        if find(&files, Role::Flat(b)).is_none() {
            missing.push(format!("FLAT beam {b}"));
        }
    }
    for &(i, j) in BASELINES.iter() {
        if find(&files, Role::Pair(i + 1, j + 1)).is_none() {
            missing.push(format!("P2VM pair {}{}", i + 1, j + 1));
        }
    }
    if !missing.is_empty() {
        return Err(CalibError::Set(format!(
            "missing {} (given: {})",
            missing.join(", "),
            files
                .iter()
                .map(|o| format!("{} = {}", o.path.display(), o.role))
                .collect::<Vec<_>>()
                .join("; ")
        )));
    }
    // The reference layout: the first pair's (raw ESO darks may lack OI_WAVELENGTH).
    let ref_idx = find(&files, Role::Pair(1, 2)).expect("checked");
    let layout = files[ref_idx].rec.layout().clone();
    layout
        .validate()
        .map_err(|m| input(&files[ref_idx].path, format!("layout: {m}")))?;
    for o in &files {
        same_layout(&layout, o.rec.layout()).map_err(|m| {
            input(
                &o.path,
                format!("{m} (reference {})", files[ref_idx].path.display()),
            )
        })?;
    }
    let regions = layout
        .outputs()
        .map_err(|m| input(&files[ref_idx].path, m))?;
    let nwave = layout.wavelengths_m.len();
    let npol = layout.polarization.count();
    let nx = layout.nx;
    let npix = layout.npix();
    let nout_all = npix / nx; // outputs × channels × polarizations
    let dark_idx = find(&files, Role::Dark).expect("checked");
    // A base for the product's header: the reference scan's keywords without those that
    // describe an exposure (DPR, shutters), so the product is not mistaken for a raw file.
    let mut header = files[ref_idx].rec.header().clone();
    header
        .keywords
        .retain(|k| !(k.name.starts_with("ESO DPR") || k.name.starts_with("ESO INS SHUT")));
    let gain = opts
        .gain
        .or_else(|| files[ref_idx].rec.header().gain())
        .or_else(|| files.iter().find_map(|o| o.rec.header().gain()))
        .ok_or_else(|| {
            CalibError::Set("no detector gain (ESO INS DET3 GAIN) in any file: give --gain".into())
        })?;
    if !(gain.is_finite() && gain > 0.0) {
        return Err(CalibError::Set(format!("detector gain {gain} must be > 0")));
    }
    let mut block = FrameBlock::default();

    // 1. Dark.
    let mut dark_from_map = false;
    let (dark_mean, dark_sigma) = {
        let o = &mut files[dark_idx];
        let n = o.rec.n_frames();
        if n == 1 && o.rec.header().dpr_type().is_none() {
            // An ESO dark map: its mean and σ as they are (DESIGN.md §10).
            let (m, sd, l) = read_dark_map(&o.path)?;
            if l.npix() != npix {
                return Err(input(
                    &o.path,
                    format!("dark map of {} pixels, the set has {npix}", l.npix()),
                ));
            }
            dark_from_map = true;
            (m, sd)
        } else {
            if n < 2 {
                return Err(input(
                    &o.path,
                    format!("DARK with {n} frame(s): at least 2 are needed for σ"),
                ));
            }
            dark_statistics(o.rec.as_mut())?
        }
    };
    let bad_pixels: Vec<bool> = {
        let mut s: Vec<f64> = dark_sigma
            .iter()
            .copied()
            .filter(|x| x.is_finite())
            .collect();
        let med_s = median(&mut s);
        let mut m: Vec<f64> = dark_mean
            .iter()
            .copied()
            .filter(|x| x.is_finite())
            .collect();
        let med_m = median(&mut m);
        let mut dev: Vec<f64> = m.iter().map(|x| (x - med_m).abs()).collect();
        let mad = (1.4826 * median(&mut dev)).max(1.0);
        (0..npix)
            .map(|p| {
                let (mu, sd) = (dark_mean[p], dark_sigma[p]);
                !(mu.is_finite() && sd.is_finite())
                    || sd <= 0.0
                    || sd > 5.0 * med_s
                    || (mu - med_m).abs() > 10.0 * mad
            })
            .collect()
    };
    let n_bad = bad_pixels.iter().filter(|&&b| b).count();
    if n_bad * 2 > npix {
        return Err(input(
            &files[dark_idx].path,
            format!("{n_bad} of {npix} pixels flagged bad: is this a DARK?"),
        ));
    }
    // Noise variance of one output (e⁻², nx pixels summed).
    let out_var_dark: Vec<f64> = (0..nout_all)
        .map(|o| (0..nx).map(|s| dark_sigma[o * nx + s].powi(2)).sum::<f64>() / (gain * gain))
        .collect();

    // Mean outputs (e⁻) of a whole exposure.
    let mean_outputs =
        |o: &mut Opened, block: &mut FrameBlock| -> Result<(Vec<f64>, usize), CalibError> {
            let mut acc = vec![0.0; nout_all];
            let mut q = vec![0.0; nout_all];
            let mut k = 0;
            while o.rec.read_frames(k, BLOCK, block)? > 0 {
                for i in 0..block.len() {
                    outputs_e(
                        block.frame(i, npix),
                        &dark_mean,
                        &bad_pixels,
                        gain,
                        nx,
                        &mut q,
                    );
                    for (a, x) in acc.iter_mut().zip(&q) {
                        *a += x;
                    }
                }
                k += block.len();
            }
            if k == 0 {
                return Err(input(&o.path, "no frames"));
            }
            Ok((acc.iter().map(|a| a / k as f64).collect(), k))
        };
    // Output index of region r, channel j, polarization p (frame layout / nx).
    let oidx = |r: usize, j: usize, p: usize| (N_OUT * (j + nwave * p)) + r;

    // 2. Flats → transmissions T[k][r][t] and the flat flux per beam and channel.
    let nk = nwave * npol;
    let mut trans = vec![[[0.0f64; N_TEL]; N_OUT]; nk];
    let mut flat_flux = vec![[0.0f64; N_TEL]; nk];
    for b in 0..N_TEL {
        let idx = find(&files, Role::Flat(b + 1)).expect("checked");
        let (m, nf) = mean_outputs(&mut files[idx], &mut block)?;
        for k in 0..nk {
            let (j, p) = (k % nwave, k / nwave);
            let mut total = 0.0;
            let mut noise = 0.0;
            for (r, reg) in regions.iter().enumerate() {
                let (i1, i2) = BASELINES[reg.baseline];
                if i1 == b || i2 == b {
                    total += m[oidx(r, j, p)];
                    noise += out_var_dark[oidx(r, j, p)];
                }
            }
            let sigma_mean = (noise / nf as f64).sqrt();
            if !(total > 10.0 * sigma_mean && total > 0.0) {
                return Err(input(
                    &files[idx].path,
                    format!(
                        "FLAT beam {}: no flux in channel {j} ({total:.3} e⁻/DIT over its 12 outputs, noise {sigma_mean:.3}): did the shutter open?",
                        b + 1
                    ),
                ));
            }
            flat_flux[k][b] = total;
            for (r, reg) in regions.iter().enumerate() {
                let (i1, i2) = BASELINES[reg.baseline];
                if i1 == b || i2 == b {
                    trans[k][r][b] = m[oidx(r, j, p)] / total;
                }
            }
        }
    }

    // 3. Pairs.
    let lambda0_m = opts.lambda0_um * 1e-6;
    let mut coefficients = vec![vec![OutputCoefficients::default(); N_OUT]; nk];
    for k in 0..nk {
        for r in 0..N_OUT {
            coefficients[k][r].transmission = trans[k][r];
        }
    }
    let mut pair_quality = vec![];
    // Scans without recorded commands use the ellipse method (DESIGN.md §10); its OPD sign
    // comes from the WAVE: every output's phase relative to output A of its baseline, fitted
    // there against the commanded OPD, fixes the direction in which the ellipse turns.
    let mut no_commands = [false; N_BASE];
    for (bl, &(bi, bj)) in BASELINES.iter().enumerate() {
        let idx = find(&files, Role::Pair(bi + 1, bj + 1)).expect("checked");
        let opdc = files[idx].rec.opdc()?;
        no_commands[bl] = opdc.as_ref().is_none_or(|t| t.piezo_dl_offset.is_none());
    }
    let wave_ref: Option<Vec<[f64; N_OUT]>> = if let Some(bl) = no_commands.iter().position(|&b| b)
    {
        let (bi, bj) = BASELINES[bl];
        let pidx = find(&files, Role::Pair(bi + 1, bj + 1)).expect("checked");
        let Some(w) = find(&files, Role::Wave) else {
            return Err(input(
                &files[pidx].path,
                "no recorded piezo commands (OPDC PIEZO_DL_OFFSET) and no WAVE in the set: the \
                 ellipse method takes the sign of the OPD from a WAVE file's group delay; add the \
                 WAVE or record the commands",
            ));
        };
        let pair_path = files[pidx].path.clone();
        let o = &mut files[w];
        let path = o.path.clone();
        let taps = o
            .rec
            .header()
            .piezo_taps()
            .or_else(|| header.piezo_taps())
            .ok_or_else(|| input(&path, "WAVE: no piezo taps (ESO FT KAL P{t}_RESP{k})"))?;
        let opdc = o.rec.opdc()?;
        let Some((otime, volts)) = opdc.as_ref().and_then(|t| {
            t.piezo_dl_offset
                .as_ref()
                .map(|v| (t.time_us.clone(), v.clone()))
        }) else {
            return Err(input(
                &path,
                format!(
                    "WAVE: no recorded piezo commands (OPDC PIEZO_DL_OFFSET) to give the OPD sign \
                     of the ellipse method ({} has no commands either)",
                    pair_path.display()
                ),
            ));
        };
        let mut xtx = vec![[Matrix3::<f64>::zeros(); N_BASE]; nk];
        let mut xty = vec![Vector3::<f64>::zeros(); nout_all];
        let mut q = vec![0.0; nout_all];
        let mut used = 0usize;
        used += for_each_commanded_frame(
            &mut *o.rec,
            &otime,
            &volts,
            &taps,
            &mut block,
            |frame, piston| {
                outputs_e(frame, &dark_mean, &bad_pixels, gain, nx, &mut q);
                for k in 0..nk {
                    let (j, p) = (k % nwave, k / nwave);
                    let scale = lambda0_m / layout.wavelengths_m[j];
                    let xb: [Vector3<f64>; N_BASE] = std::array::from_fn(|b| {
                        let (i1, i2) = BASELINES[b];
                        let phi = (piston[i2] - piston[i1]) * scale;
                        Vector3::new(1.0, phi.sin(), phi.cos())
                    });
                    for b in 0..N_BASE {
                        xtx[k][b] += xb[b] * xb[b].transpose();
                    }
                    for (r, reg) in regions.iter().enumerate() {
                        let oi = oidx(r, j, p);
                        xty[oi] += xb[reg.baseline] * q[oi];
                    }
                }
            },
        )?;
        if used < 20 {
            return Err(input(
                &path,
                format!("WAVE: only {used} frames have recorded commands"),
            ));
        }
        let mut out = vec![[0.0; N_OUT]; nk];
        for k in 0..nk {
            let (j, p) = (k % nwave, k / nwave);
            let mut raw = [0.0; N_OUT];
            for (r, reg) in regions.iter().enumerate() {
                let inv = xtx[k][reg.baseline].try_inverse().ok_or_else(|| {
                    input(
                        &path,
                        format!("WAVE: channel {j}: the scan does not sample the fringe phase of baseline {} (singular fit)", reg.baseline),
                    )
                })?;
                let beta = inv * xty[oidx(r, j, p)];
                raw[r] = beta[1].atan2(beta[2]);
            }
            for (r, reg) in regions.iter().enumerate() {
                let a = regions
                    .iter()
                    .position(|g| g.baseline == reg.baseline && g.output == 0)
                    .unwrap_or(r);
                out[k][r] = raw[r] - raw[a];
            }
        }
        Some(out)
    } else {
        None
    };
    let mut notes = vec![];
    for (bl, &(bi, bj)) in BASELINES.iter().enumerate() {
        let idx = find(&files, Role::Pair(bi + 1, bj + 1)).expect("checked");
        let o = &mut files[idx];
        let path = o.path.clone();
        let taps = o
            .rec
            .header()
            .piezo_taps()
            .or_else(|| header.piezo_taps())
            .ok_or_else(|| {
                input(
                    &path,
                    "no piezo taps (ESO FT KAL P{t}_RESP{k}) to turn the recorded commands into OPD",
                )
            })?;
        let opdc = o.rec.opdc()?;
        let volts = opdc.as_ref().and_then(|t| {
            t.piezo_dl_offset
                .as_ref()
                .map(|v| (t.time_us.clone(), v.clone()))
        });
        let (otime, volts) = volts.unwrap_or_default();
        // Φ (rad at λ0) after each OPDC row's commands: frame at row m sees the FIR of rows < m.
        let phase_at = |m: usize| -> Option<f64> {
            if m < 5 {
                return None;
            }
            let mut s = 0.0;
            for kk in 0..5 {
                let v = volts[m - 1 - kk];
                s += taps[bj][kk] * v[bj] as f64 - taps[bi][kk] * v[bi] as f64;
            }
            Some(s)
        };
        // Without commands: Φ per frame from the ellipse method, up to its sign (fixed below
        // from the WAVE) and an offset (irrelevant: the phases are relative to output A).
        let ellipse: Option<Vec<f64>> = if no_commands[bl] {
            let abcd: [usize; 4] = std::array::from_fn(|l| {
                regions
                    .iter()
                    .position(|g| g.baseline == bl && g.output as usize == l)
                    .expect("validated layout: A, B, C, D per baseline")
            });
            let mut xs = vec![vec![]; nk];
            let mut ys = vec![vec![]; nk];
            let mut q = vec![0.0; nout_all];
            let mut k0 = 0;
            while o.rec.read_frames(k0, BLOCK, &mut block)? > 0 {
                for i in 0..block.len() {
                    outputs_e(
                        block.frame(i, npix),
                        &dark_mean,
                        &bad_pixels,
                        gain,
                        nx,
                        &mut q,
                    );
                    for k in 0..nk {
                        let (j, p) = (k % nwave, k / nwave);
                        let v = |l: usize| q[oidx(abcd[l], j, p)];
                        xs[k].push(v(2) - v(0));
                        ys[k].push(v(3) - v(1));
                    }
                }
                k0 += block.len();
            }
            // Per channel, the angle scaled to λ0 (ψ_k λ_k/λ0 = ±Φ + const), centred; the
            // channels' signs aligned on the first usable one, then averaged.
            let mut per: Vec<Vec<f64>> = vec![];
            for k in 0..nk {
                let j = k % nwave;
                if let Some(mut a) = ellipse_angles(&xs[k], &ys[k]) {
                    let sc = layout.wavelengths_m[j] / lambda0_m;
                    let m = a.iter().sum::<f64>() / a.len() as f64;
                    for x in a.iter_mut() {
                        *x = (*x - m) * sc;
                    }
                    per.push(a);
                }
            }
            if per.is_empty() {
                return Err(input(
                    &path,
                    format!(
                        "P2VM pair {}{}: no recorded commands and the outputs C − A, D − B trace no ellipse in any channel (ellipse method): did the scan run?",
                        bi + 1,
                        bj + 1
                    ),
                ));
            }
            let nf = per[0].len();
            let mut phi = vec![0.0; nf];
            for a in &per {
                let c: f64 = a.iter().zip(&per[0]).map(|(x, y)| x * y).sum();
                let sgn = if c < 0.0 { -1.0 } else { 1.0 };
                for (f, x) in phi.iter_mut().zip(a) {
                    *f += sgn * x / per.len() as f64;
                }
            }
            Some(phi)
        } else {
            None
        };
        let mut xtx = vec![Matrix3::<f64>::zeros(); nk];
        let mut xty = vec![Vector3::<f64>::zeros(); nout_all];
        let mut syy = vec![0.0f64; nout_all];
        let mut q = vec![0.0; nout_all];
        let mut used = 0usize;
        let mut k0 = 0;
        let mut cursor = 0usize;
        while o.rec.read_frames(k0, BLOCK, &mut block)? > 0 {
            for i in 0..block.len() {
                let phi0 = if let Some(e) = &ellipse {
                    e.get(k0 + i).copied()
                } else {
                    let t = block.time_us[i];
                    while cursor < otime.len() && otime[cursor] < t {
                        cursor += 1;
                    }
                    if cursor >= otime.len() || otime[cursor] != t {
                        continue;
                    }
                    phase_at(cursor)
                };
                let Some(phi0) = phi0 else {
                    continue;
                };
                outputs_e(
                    block.frame(i, npix),
                    &dark_mean,
                    &bad_pixels,
                    gain,
                    nx,
                    &mut q,
                );
                for k in 0..nk {
                    let j = k % nwave;
                    let p = k / nwave;
                    let phi = phi0 * lambda0_m / layout.wavelengths_m[j];
                    let x = Vector3::new(1.0, phi.sin(), phi.cos());
                    xtx[k] += x * x.transpose();
                    for r in 0..N_OUT {
                        let oi = oidx(r, j, p);
                        xty[oi] += x * q[oi];
                        syy[oi] += q[oi] * q[oi];
                    }
                }
                used += 1;
            }
            k0 += block.len();
        }
        if used < 20 {
            return Err(input(
                &path,
                if no_commands[bl] {
                    format!("only {used} frames (ellipse method)")
                } else {
                    format!(
                        "only {used} frames have recorded commands (OPDC TIME must match the frames)"
                    )
                },
            ));
        }
        let mut chi2 = 0.0;
        let mut contrast = 0.0;
        let mut ncount = 0.0;
        let mut ratio = [0.0; 2];
        for k in 0..nk {
            let (j, p) = (k % nwave, k / nwave);
            let inv = xtx[k].try_inverse().ok_or_else(|| {
                input(
                    &path,
                    format!("channel {j}: the scan does not sample the fringe phase (singular fit): did the piezo move?"),
                )
            })?;
            let beta: Vec<Vector3<f64>> = (0..N_OUT).map(|r| inv * xty[oidx(r, j, p)]).collect();
            // Fluxes of the two beams from the constant terms: c₀_r = T_ri F_i + T_rj F_j.
            let (mut a11, mut a12, mut a22, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for r in 0..N_OUT {
                let (ti, tj) = (trans[k][r][bi], trans[k][r][bj]);
                let c0 = beta[r][0];
                a11 += ti * ti;
                a12 += ti * tj;
                a22 += tj * tj;
                b1 += ti * c0;
                b2 += tj * c0;
            }
            let det = a11 * a22 - a12 * a12;
            let fi = (a22 * b1 - a12 * b2) / det;
            let fj = (a11 * b2 - a12 * b1) / det;
            for (n, (t, f)) in [(bi, fi), (bj, fj)].iter().enumerate() {
                let rel = f / flat_flux[k][*t];
                if !(rel.is_finite() && rel > 0.05) {
                    return Err(input(
                        &path,
                        format!(
                            "P2VM pair {}{}: beam {} has {:.1} % of its flat flux in channel {j}: did its shutter open? (singular pair)",
                            bi + 1,
                            bj + 1,
                            t + 1,
                            100.0 * rel
                        ),
                    ));
                }
                ratio[n] += rel / nk as f64;
            }
            let mut phase_a = 0.0;
            for (r, reg) in regions.iter().enumerate() {
                if reg.baseline != bl {
                    continue;
                }
                let (a_sin, b_cos) = (beta[r][1], beta[r][2]);
                let amp = a_sin.hypot(b_cos);
                let phi = a_sin.atan2(b_cos);
                if reg.output == 0 {
                    phase_a = phi;
                }
                let c = &mut coefficients[k][r];
                c.coherence[bl] = amp / (fi * fj).sqrt();
                c.phase[bl] = phi;
                c.c_matrix[bl] = beta[r][0];
                let cc = c.coherence[bl] / (2.0 * (trans[k][r][bi] * trans[k][r][bj]).sqrt());
                contrast += cc;
                let oi = oidx(r, j, p);
                let rss = (syy[oi] - 2.0 * beta[r].dot(&xty[oi])
                    + (beta[r].transpose() * xtx[k] * beta[r])[0])
                    .max(0.0);
                let var = out_var_dark[oi] + beta[r][0].max(0.0);
                chi2 += rss / ((used as f64 - 3.0) * var);
                ncount += 1.0;
            }
            for (r, reg) in regions.iter().enumerate() {
                if reg.baseline == bl {
                    let c = &mut coefficients[k][r];
                    c.phase[bl] = (c.phase[bl] - phase_a + PI).rem_euclid(2.0 * PI) - PI;
                }
            }
        }
        if let (true, Some(wr)) = (no_commands[bl], &wave_ref) {
            // The ellipse's sign: the output phases (relative to A) must agree with the WAVE's,
            // fitted there against the commanded OPD; the wrong sign mirrors them (B, D).
            let (mut score, mut n) = (0.0, 0.0);
            for k in 0..nk {
                for (r, reg) in regions.iter().enumerate() {
                    if reg.baseline == bl {
                        let ph = coefficients[k][r].phase[bl];
                        score += (ph - wr[k][r]).cos() - (-ph - wr[k][r]).cos();
                        n += 1.0;
                    }
                }
            }
            if score.is_nan() || score.abs() <= 0.2 * n {
                return Err(input(
                    &path,
                    format!(
                        "P2VM pair {}{}: no recorded commands, and the WAVE does not tell the OPD sign of the ellipse method (agreement {:.2} of ±2)",
                        bi + 1,
                        bj + 1,
                        score / n
                    ),
                ));
            }
            if score < 0.0 {
                for k in 0..nk {
                    for (r, reg) in regions.iter().enumerate() {
                        if reg.baseline == bl {
                            let c = &mut coefficients[k][r];
                            c.phase[bl] = (-c.phase[bl] + PI).rem_euclid(2.0 * PI) - PI;
                        }
                    }
                }
            }
            notes.push(format!(
                "P2VM pair {}{} {}: no recorded commands; OPD from the ellipse method, its sign from the WAVE ({} rotation; agreement {:.2}, 1 for ideal ABCD quadrature)",
                bi + 1,
                bj + 1,
                path.display(),
                if score < 0.0 { "reversed" } else { "direct" },
                score.abs() / n
            ));
        }
        let contrast = contrast / ncount;
        if contrast < 0.05 {
            return Err(input(
                &path,
                format!(
                    "P2VM pair {}{}: no fringes (mean contrast {contrast:.3}): did the scan run?",
                    bi + 1,
                    bj + 1
                ),
            ));
        }
        pair_quality.push(PairQuality {
            pair: (bi + 1, bj + 1),
            file: path,
            frames: used,
            chi2_reduced: chi2 / ncount,
            contrast,
            flux_ratio: ratio,
        });
    }

    if dark_from_map {
        notes.push(format!(
            "DARK {}: a dark map (mean and σ used as they are)",
            files[dark_idx].path.display()
        ));
    }
    let mut product = P2vmProduct {
        wavelengths_m: layout.wavelengths_m.clone(),
        bandwidths_m: layout.bandwidths_m.clone(),
        polarization: layout.polarization,
        detector: layout.regions.clone(),
        regions: regions.clone(),
        coefficients,
        nx,
        dark_mean: Some(dark_mean.clone()),
        dark_sigma: Some(dark_sigma.clone()),
        bad_pixels: Some(bad_pixels.clone()),
        gain_adu_per_e: Some(gain),
        // What write_p2vm will write (the phases in memory are ours whatever the file's).
        eso_convention: true,
        notes: vec![],
    };
    let mut wave_offsets = None;
    if let Some(w) = find(&files, Role::Wave) {
        // WAVE phase reference: the four beams scan with recorded commands; the coherent fluxes
        // through the A-referenced P2VM, de-rotated by the commanded phase, average to
        // e^{iθ_b}: the phase of output A that the A-reference removed. Taking it out of every
        // output's phase makes the phases absolute (Φ = 0 at zero commanded OPD).
        let o = &mut files[w];
        let path = o.path.clone();
        let taps = o
            .rec
            .header()
            .piezo_taps()
            .or_else(|| header.piezo_taps())
            .ok_or_else(|| input(&path, "WAVE: no piezo taps (ESO FT KAL P{t}_RESP{k})"))?;
        let opdc = o.rec.opdc()?;
        let Some((otime, volts)) = opdc.as_ref().and_then(|t| {
            t.piezo_dl_offset
                .as_ref()
                .map(|v| (t.time_us.clone(), v.clone()))
        }) else {
            return Err(input(
                &path,
                "WAVE: no recorded piezo commands (OPDC PIEZO_DL_OFFSET) for the phase reference",
            ));
        };
        let p2vm_a: Vec<P2vm> = product.p2vm().into_iter().map(|(p, _)| p).collect();
        let mut acc = vec![[num_complex::Complex64::new(0.0, 0.0); N_BASE]; nk];
        let mut q = vec![0.0; nout_all];
        let mut used = 0usize;
        used += for_each_commanded_frame(
            &mut *o.rec,
            &otime,
            &volts,
            &taps,
            &mut block,
            |frame, piston| {
                outputs_e(frame, &dark_mean, &bad_pixels, gain, nx, &mut q);
                for k in 0..nk {
                    let (j, p) = (k % nwave, k / nwave);
                    let scale = lambda0_m / layout.wavelengths_m[j];
                    let qv = nalgebra::SVector::<f64, N_OUT>::from_fn(|r, _| q[oidx(r, j, p)]);
                    let x = p2vm_a[k] * qv;
                    for (b, &(bi, bj)) in BASELINES.iter().enumerate() {
                        let g = num_complex::Complex64::new(x[N_TEL + b], x[N_TEL + N_BASE + b]);
                        let phi = (piston[bj] - piston[bi]) * scale;
                        acc[k][b] += g * num_complex::Complex64::from_polar(1.0, -phi);
                    }
                }
            },
        )?;
        if used < 20 {
            return Err(input(
                &path,
                format!("WAVE: only {used} frames have recorded commands"),
            ));
        }
        let mut offsets = vec![[0.0; N_BASE]; nk];
        let mut rms = 0.0;
        for k in 0..nk {
            for b in 0..N_BASE {
                let theta = acc[k][b].arg();
                offsets[k][b] = theta;
                rms += theta * theta;
                for (r, reg) in regions.iter().enumerate() {
                    if reg.baseline == b {
                        let c = &mut product.coefficients[k][r];
                        c.phase[b] = (c.phase[b] - theta + PI).rem_euclid(2.0 * PI) - PI;
                    }
                }
            }
        }
        notes.push(format!(
            "WAVE {}: phase reference applied ({used} frames; RMS offset of output A {:.2}°)",
            path.display(),
            (rms / (nk * N_BASE) as f64).sqrt().to_degrees()
        ));
        wave_offsets = Some(offsets);
    }
    let instrument = product.instrument(None, Some(gain))?;
    let mut p2vm = vec![];
    let mut cond = vec![];
    let mut weak = vec![];
    for (k, v) in instrument.v2pm.iter().enumerate() {
        let (p, qlt) = pseudo_inverse(v);
        if qlt.weak_singular_values > 0 {
            notes.push(format!(
                "channel {} polarization {}: {} singular value(s) below 0.1 of the largest (condition number {:.1})",
                k % nwave,
                k / nwave,
                qlt.weak_singular_values,
                qlt.condition_number
            ));
        }
        p2vm.push(p);
        cond.push(qlt.condition_number);
        weak.push(qlt.weak_singular_values);
    }
    let mut flux_cons: f64 = 0.0;
    for rows in &product.coefficients {
        for b in 0..N_BASE {
            let (mut re, mut im, mut s) = (0.0, 0.0, 0.0);
            for (r, reg) in regions.iter().enumerate() {
                if reg.baseline == b {
                    let c = &rows[r];
                    re += c.coherence[b] * c.phase[b].cos();
                    im += c.coherence[b] * c.phase[b].sin();
                    s += c.coherence[b];
                }
            }
            flux_cons = flux_cons.max(re.hypot(im) / s);
        }
    }
    let quality = CalibQuality {
        condition_number: cond,
        weak_singular_values: weak,
        flux_conservation: flux_cons,
        pairs: pair_quality,
        bad_pixels: n_bad,
        coherence_avg: product.coherence_avg(),
        wave_offsets,
        notes,
    };
    Ok(Calibration {
        product,
        instrument,
        p2vm,
        quality,
        files: files.iter().map(|o| (o.path.clone(), o.role)).collect(),
        header,
    })
}

/// The ellipse method (DESIGN.md §10): the points `(X, Y) = (C − A, D − B)` of one channel trace
/// an ellipse, an affine image of the circle `(cos φ, sin φ)`, as the OPD scans. The conic
/// `a u² + b uv + c v² + d u + e v = 1` (coordinates centred on the mean and scaled to unit RMS
/// radius) is fitted by linear least squares; the centre, axes and tilt it gives map the ellipse
/// onto the unit circle, on which the angle of each point is `±φ + const` exactly. Returns the
/// angles unwrapped in time, or `None` when the points do not lie on an ellipse.
fn ellipse_angles(x: &[f64], y: &[f64]) -> Option<Vec<f64>> {
    let n = x.len();
    if n < 20 || y.len() != n {
        return None;
    }
    let mx = x.iter().sum::<f64>() / n as f64;
    let my = y.iter().sum::<f64>() / n as f64;
    let s = (x
        .iter()
        .zip(y)
        .map(|(a, b)| (a - mx).powi(2) + (b - my).powi(2))
        .sum::<f64>()
        / n as f64)
        .sqrt();
    if !(s.is_finite() && s > 0.0) {
        return None;
    }
    let mut ata = nalgebra::SMatrix::<f64, 5, 5>::zeros();
    let mut atb = nalgebra::SVector::<f64, 5>::zeros();
    for (a, b) in x.iter().zip(y) {
        let (u, v) = ((a - mx) / s, (b - my) / s);
        let row = nalgebra::SVector::<f64, 5>::new(u * u, u * v, v * v, u, v);
        ata += row * row.transpose();
        atb += row;
    }
    let p = ata.lu().solve(&atb)?;
    let m = nalgebra::Matrix2::new(p[0], p[1] / 2.0, p[1] / 2.0, p[2]);
    // Centre: 2 M p0 = −(d, e); then (w)ᵀ M w = 1 + p0ᵀ M p0 with w = point − p0.
    let p0 = (2.0 * m)
        .lu()
        .solve(&nalgebra::Vector2::new(-p[3], -p[4]))?;
    let g = 1.0 + (p0.transpose() * m * p0)[0];
    if !(g.is_finite() && g > 0.0) {
        return None;
    }
    let l = (m / g).cholesky()?.l();
    let mut out = Vec::with_capacity(n);
    let mut prev = 0.0;
    let mut acc = 0.0;
    for (i, (a, b)) in x.iter().zip(y).enumerate() {
        let w = nalgebra::Vector2::new((a - mx) / s - p0[0], (b - my) / s - p0[1]);
        let u = l.transpose() * w;
        let ang = u[1].atan2(u[0]);
        if i == 0 {
            acc = ang;
        } else {
            acc += (ang - prev + PI).rem_euclid(2.0 * PI) - PI;
        }
        prev = ang;
        out.push(acc);
    }
    Some(out)
}
