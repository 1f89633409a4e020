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
//! Not implemented (the caller gets a clear error): the ellipse method for scans without
//! recorded commands.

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
    // Roles.
    let mut files: Vec<Opened> = Vec::new();
    for p in paths {
        let rec = open_recording(p, None)?;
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
    const BLOCK: usize = 1024;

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
            let mut s1 = vec![0.0f64; npix];
            let mut s2 = vec![0.0f64; npix];
            // Shift by the first frame for a stable variance.
            let mut shift = vec![0.0f64; npix];
            let mut k = 0;
            while o.rec.read_frames(k, BLOCK, &mut block)? > 0 {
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
            (mean, sigma)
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
        let Some((otime, volts)) = volts else {
            return Err(input(
                &path,
                "no recorded piezo commands (OPDC PIEZO_DL_OFFSET): the OPD would have to come from \
                 the ellipse method with its sign from a WAVE file's group delay, which this version \
                 does not implement; record the commands",
            ));
        };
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
        let mut xtx = vec![Matrix3::<f64>::zeros(); nk];
        let mut xty = vec![Vector3::<f64>::zeros(); nout_all];
        let mut syy = vec![0.0f64; nout_all];
        let mut q = vec![0.0; nout_all];
        let mut used = 0usize;
        let mut k0 = 0;
        let mut cursor = 0usize;
        while o.rec.read_frames(k0, BLOCK, &mut block)? > 0 {
            for i in 0..block.len() {
                let t = block.time_us[i];
                while cursor < otime.len() && otime[cursor] < t {
                    cursor += 1;
                }
                if cursor >= otime.len() || otime[cursor] != t {
                    continue;
                }
                let Some(phi0) = phase_at(cursor) else {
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
                format!(
                    "only {used} frames have recorded commands (OPDC TIME must match the frames)"
                ),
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

    let mut notes = vec![];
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
        eso_convention: false,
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
        let mut k0 = 0;
        let mut cursor = 0usize;
        while o.rec.read_frames(k0, BLOCK, &mut block)? > 0 {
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
                    let scale = lambda0_m / layout.wavelengths_m[j];
                    let qv = nalgebra::SVector::<f64, N_OUT>::from_fn(|r, _| q[oidx(r, j, p)]);
                    let x = p2vm_a[k] * qv;
                    for (b, &(bi, bj)) in BASELINES.iter().enumerate() {
                        let g = num_complex::Complex64::new(x[N_TEL + b], x[N_TEL + N_BASE + b]);
                        let phi = (piston[bj] - piston[bi]) * scale;
                        acc[k][b] += g * num_complex::Complex64::from_polar(1.0, -phi);
                    }
                }
                used += 1;
            }
            k0 += block.len();
        }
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
