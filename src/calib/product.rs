//! The P2VM product (DESIGN.md §7 "P2VM", §10 "P2VM product"): the ESO `P2VM_FT` layout.
//!
//! - `IMAGING_DETECTOR_FT` (the regions, file order), `OI_WAVELENGTH` (EXTVER 20, or 21 and 22
//!   per polarization in split mode);
//! - `P2VM_FT`, one row per region: `REGNAME`, `TRANSMISSION (nwave,4)`, `COHERENCE (nwave,6)`,
//!   `PHASE (nwave,6)` (radians), `C MATRIX (nwave,6)`, `TDIM` with the wavelength fastest;
//! - our product also carries the dark: `IMAGING_DATA_FT` (its mean) and `IMAGING_ERR_FT` (its
//!   σ), one row each, as an ESO dark map, and `IMAGING_BADPIX_FT` (1 = bad pixel).
//!
//! Phase convention (DESIGN.md §11 "Phase convention of ESO files"). In memory
//! ([`OutputCoefficients::phase`]) φ is the phase of the V2PM of [`crate::instrument`]:
//! `q = T·F + coh·(cos φ ReΓ + sin φ ImΓ)`, with `COHERENCE = 2√(T_i T_j)·C` and Γ's phase
//! `+2π(P_j − P_i)/λ`. The ESO pipeline's Γ is the conjugate of ours, so its `PHASE` column
//! (radians, values in [0, 2π)) holds −φ: its non-reversed regions (34, 24) have output B at
//! A − π/2 and its reversed ones (32, 31, 41, 21) at A + π/2. The file keeps one convention,
//! ESO's, so that the same file means the same thing to ESO tools and to ours:
//!
//! - [`write_p2vm`] writes −φ and says so with `ESO PRO P2VM PHASE CONV = 'ESO'`;
//! - [`load_p2vm`] negates `PHASE` when the keyword is absent (the ESO pipeline's own files) or
//!   `'ESO'`; products of earlier versions of this project wrote φ itself with
//!   `'GRAVITY-FT'`, and are still read as they were written; any other value is read as ESO's,
//!   with a note ([`P2vmProduct::notes`]) that replay's summary shows.

use super::CalibError;
use crate::geometry::{parse_regname, RegionName, BASELINES, N_BASE, N_TEL};
use crate::instrument::{pseudo_inverse, Instrument, P2vm, P2vmQuality, Polarization, V2pm, N_OUT};
use crate::io::fits::{read_primary_header, read_table, read_table_version, write_tables};
use crate::io::fits::{Column, ColumnData, Table};
use crate::io::{DetectorRegion, Header, KeyValue};
use std::path::Path;

/// Header keyword naming the phase convention of the `PHASE` column.
pub const PHASE_CONV_KEY: &str = "ESO PRO P2VM PHASE CONV";
/// Its value for ESO's sign (what [`write_p2vm`] writes, and how a file without it is read).
pub const PHASE_CONV_ESO: &str = "ESO";
/// Its value in products of earlier versions, whose `PHASE` had this project's sign (read as
/// written, not negated).
pub const PHASE_CONV_LEGACY: &str = "GRAVITY-FT";

/// The fitted coefficients of one output (region) in one channel and polarization.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OutputCoefficients {
    /// Transmission of each beam.
    pub transmission: [f64; N_TEL],
    /// Coherence `2√(T_i T_j)·C` per baseline (0 except on the region's own).
    pub coherence: [f64; N_BASE],
    /// Phase φ (rad, our convention) per baseline.
    pub phase: [f64; N_BASE],
    /// Constant term of the fit (e⁻ per DIT) per baseline (informative).
    pub c_matrix: [f64; N_BASE],
}

/// A P2VM product in memory (ours, or the ESO pipeline's).
#[derive(Debug, Clone, PartialEq)]
pub struct P2vmProduct {
    /// Effective wavelengths (m).
    pub wavelengths_m: Vec<f64>,
    /// Bandwidths (m).
    pub bandwidths_m: Vec<f64>,
    /// Polarization mode.
    pub polarization: Polarization,
    /// Rows of `IMAGING_DETECTOR_FT` (24, or 48 interleaved).
    pub detector: Vec<DetectorRegion>,
    /// The 24 outputs of one polarization, file order.
    pub regions: Vec<RegionName>,
    /// Coefficients, index `[j + nwave·p][r]`.
    pub coefficients: Vec<Vec<OutputCoefficients>>,
    /// Pixels per output (from the dark; 1 without one).
    pub nx: usize,
    /// Dark mean per pixel (ADU), when the product has one.
    pub dark_mean: Option<Vec<f64>>,
    /// Dark σ per pixel (ADU).
    pub dark_sigma: Option<Vec<f64>>,
    /// Bad pixels.
    pub bad_pixels: Option<Vec<bool>>,
    /// `ESO INS DET3 GAIN` of the product's header (ADU/e⁻ as this project uses it).
    pub gain_adu_per_e: Option<f64>,
    /// True when the file's phases were in the ESO pipeline's convention (and negated on
    /// reading): every file but an older product with `PHASE CONV = 'GRAVITY-FT'`.
    pub eso_convention: bool,
    /// What the reader noticed and the caller should report (an unknown phase convention).
    pub notes: Vec<String>,
}

impl P2vmProduct {
    /// Number of channels.
    pub fn nwave(&self) -> usize {
        self.wavelengths_m.len()
    }

    /// The V2PM per channel and polarization (`j + nwave·p`):
    /// `[T (4) | coh·cos φ (6) | coh·sin φ (6)]`, every baseline column of the row.
    pub fn v2pm(&self) -> Vec<V2pm> {
        self.coefficients
            .iter()
            .map(|rows| {
                let mut m = V2pm::zeros();
                for (r, c) in rows.iter().enumerate() {
                    for t in 0..N_TEL {
                        m[(r, t)] = c.transmission[t];
                    }
                    for b in 0..N_BASE {
                        m[(r, N_TEL + b)] = c.coherence[b] * c.phase[b].cos();
                        m[(r, N_TEL + N_BASE + b)] = c.coherence[b] * c.phase[b].sin();
                    }
                }
                m
            })
            .collect()
    }

    /// The P2VM (SVD pseudo-inverse) and its quality per channel and polarization.
    pub fn p2vm(&self) -> Vec<(P2vm, P2vmQuality)> {
        self.v2pm().iter().map(pseudo_inverse).collect()
    }

    /// Mean over regions and channels (and polarizations) of `COHERENCE/(T_i + T_j)` on each
    /// region's own baseline: the ESO `QC P2VM_COHERENCE_AVG_FT` (DESIGN.md §10).
    pub fn coherence_avg(&self) -> f64 {
        let mut s = 0.0;
        let mut n = 0usize;
        for rows in &self.coefficients {
            for (r, c) in rows.iter().enumerate() {
                let b = self.regions[r].baseline;
                let (i, j) = BASELINES[b];
                s += c.coherence[b] / (c.transmission[i] + c.transmission[j]);
                n += 1;
            }
        }
        s / n.max(1) as f64
    }

    /// An [`Instrument`] for the real-time core. The dark comes from the product, else from
    /// `dark` (mean, σ, nx); the gain from `gain`, else the product's header.
    pub fn instrument(
        &self,
        dark: Option<(&[f64], &[f64], usize)>,
        gain: Option<f64>,
    ) -> Result<Instrument, CalibError> {
        let (mean, sigma, nx) = match (&self.dark_mean, &self.dark_sigma, dark) {
            (_, _, Some((m, s, nx))) => (m.to_vec(), s.to_vec(), nx),
            (Some(m), Some(s), None) => (m.clone(), s.clone(), self.nx),
            _ => {
                return Err(CalibError::Numeric(
                    "the P2VM has no dark: give one (an ESO dark map or a DARK exposure)".into(),
                ))
            }
        };
        let gain = gain.or(self.gain_adu_per_e).ok_or_else(|| {
            CalibError::Numeric("no detector gain (ESO INS DET3 GAIN): give one".into())
        })?;
        let npix = mean.len();
        let bad = match &self.bad_pixels {
            Some(b) if b.len() == npix => b.clone(),
            _ => vec![false; npix],
        };
        let inst = Instrument {
            wavelengths_m: self.wavelengths_m.clone(),
            polarization: self.polarization,
            nx,
            regions: self.regions.clone(),
            gain_adu_per_e: gain,
            background_mean: mean,
            background_var: sigma.iter().map(|s| s * s).collect(),
            bad_pixels: bad,
            v2pm: self.v2pm(),
        };
        inst.validate()
            .map_err(|e| CalibError::Numeric(format!("instrument from the P2VM: {e}")))?;
        Ok(inst)
    }
}

fn f64col(name: &str, unit: &str, values: Vec<f64>, repeat: usize) -> Column {
    Column::new(name, unit, ColumnData::F64 { values, repeat })
}

fn i32col(name: &str, values: Vec<i32>, repeat: usize) -> Column {
    Column::new(name, "", ColumnData::I32 { values, repeat })
}

/// The tables of the product (after the primary header).
pub fn product_tables(p: &P2vmProduct) -> Vec<Table> {
    let nwave = p.nwave();
    let npol = p.polarization.count();
    // The detector and wavelength tables are those of a recording of the same layout.
    let layout = crate::io::Layout {
        regions: p.detector.clone(),
        wavelengths_m: p.wavelengths_m.clone(),
        bandwidths_m: p.bandwidths_m.clone(),
        nx: p.nx,
        polarization: p.polarization,
    };
    let mut tables = vec![crate::io::fits::detector_table(&layout)];
    tables.extend(crate::io::fits::wavelength_tables(&layout));
    // P2VM_FT: row ρ = r (combined) or 2r + p (split); cells with the wavelength fastest.
    let nrow = N_OUT * npol;
    let (mut tr, mut co, mut ph, mut cm) = (vec![], vec![], vec![], vec![]);
    for rho in 0..nrow {
        let (r, pol) = (rho / npol, rho % npol);
        for t in 0..N_TEL {
            for j in 0..nwave {
                tr.push(p.coefficients[j + nwave * pol][r].transmission[t] as f32);
            }
        }
        for b in 0..N_BASE {
            for j in 0..nwave {
                let c = &p.coefficients[j + nwave * pol][r];
                co.push(c.coherence[b] as f32);
                // ESO's sign (module documentation).
                ph.push((-c.phase[b]).rem_euclid(2.0 * std::f64::consts::PI) as f32);
                cm.push(c.c_matrix[b] as f32);
            }
        }
    }
    let f32c = |name: &str, unit: &str, values: Vec<f32>, repeat: usize| {
        Column::new(name, unit, ColumnData::F32 { values, repeat })
    };
    let mut t = Table::new("P2VM_FT")
        .with_column(Column::new(
            "REGNAME",
            "",
            ColumnData::Str {
                values: p.detector.iter().map(|x| x.regname.clone()).collect(),
                width: p
                    .detector
                    .iter()
                    .map(|x| x.regname.len())
                    .max()
                    .unwrap_or(0)
                    .max(6),
            },
        ))
        .with_column(f32c("TRANSMISSION", "", tr, nwave * N_TEL))
        .with_column(f32c("COHERENCE", "", co, nwave * N_BASE))
        .with_column(f32c("PHASE", "rad", ph, nwave * N_BASE))
        .with_column(f32c("C MATRIX", "e-", cm, nwave * N_BASE));
    t.set_dims("TRANSMISSION", &[nwave, N_TEL]);
    t.set_dims("COHERENCE", &[nwave, N_BASE]);
    t.set_dims("PHASE", &[nwave, N_BASE]);
    t.set_dims("C MATRIX", &[nwave, N_BASE]);
    tables.push(t);
    if let (Some(m), Some(s)) = (&p.dark_mean, &p.dark_sigma) {
        let sizex = N_OUT * p.nx;
        let sizey = nwave * npol;
        for (ext, v) in [("IMAGING_DATA_FT", m), ("IMAGING_ERR_FT", s)] {
            let mut t = Table::new(ext)
                .with_column(i32col("TIME", vec![0], 1))
                .with_column(f64col("PIX", "adu", v.clone(), v.len()));
            t.set_dims("PIX", &[sizex, sizey]);
            tables.push(t);
        }
        if let Some(b) = &p.bad_pixels {
            let mut t = Table::new("IMAGING_BADPIX_FT").with_column(i32col(
                "PIX",
                b.iter().map(|&x| x as i32).collect(),
                b.len(),
            ));
            t.set_dims("PIX", &[sizex, sizey]);
            tables.push(t);
        }
    }
    tables
}

/// Write the product atomically (`force` to overwrite). `header` gets the phase-convention,
/// polarization and gain keywords.
pub fn write_p2vm(
    path: &Path,
    product: &P2vmProduct,
    header: &Header,
    force: bool,
) -> Result<(), CalibError> {
    let mut h = header.clone();
    h.set(
        "ESO PRO CATG",
        KeyValue::Str("P2VM".into()),
        "product category",
    );
    h.set(
        PHASE_CONV_KEY,
        KeyValue::Str(PHASE_CONV_ESO.into()),
        "PHASE in the ESO pipeline's sign",
    );
    h.set(
        "ESO FT POLA MODE",
        KeyValue::Str(
            match product.polarization {
                Polarization::Combined => "COMBINED",
                Polarization::Split => "SPLIT",
            }
            .into(),
        ),
        "",
    );
    if let Some(g) = product.gain_adu_per_e {
        h.set(
            "ESO INS DET3 GAIN",
            KeyValue::Float(g),
            "[ADU/e-] FT detector gain",
        );
    }
    h.set(
        "ESO QC P2VM_COHERENCE_AVG_FT",
        KeyValue::Float(product.coherence_avg()),
        "mean COHERENCE/(Ti+Tj)",
    );
    write_tables(path, &h, &product_tables(product), force)?;
    Ok(())
}

fn content(path: &Path, ext: &str, col: Option<&str>, msg: impl Into<String>) -> CalibError {
    CalibError::Io(crate::io::IoError::content(path, ext, col, msg))
}

fn column_f64(path: &Path, t: &Table, name: &str, repeat: usize) -> Result<Vec<f64>, CalibError> {
    let (v, r) = t
        .f64_values(name)
        .ok_or_else(|| content(path, &t.extname, Some(name), "missing numeric column"))?;
    if r != repeat {
        return Err(content(
            path,
            &t.extname,
            Some(name),
            format!("{r} values per row, expected {repeat}"),
        ));
    }
    Ok(v)
}

/// Read a P2VM product: ours (with its dark) or the ESO pipeline's (`gravi_p2vm_map.fits`:
/// no dark, phases in radians in the ESO convention, negated here).
pub fn load_p2vm(path: &Path) -> Result<P2vmProduct, CalibError> {
    let header = read_primary_header(path)?;
    let mut notes = vec![];
    let eso_convention = match header.string(PHASE_CONV_KEY).map(str::trim) {
        None => true,
        Some(v) if v.eq_ignore_ascii_case(PHASE_CONV_ESO) => true,
        Some(v) if v.eq_ignore_ascii_case(PHASE_CONV_LEGACY) => false,
        Some(v) => {
            notes.push(format!(
                "{}: unknown {PHASE_CONV_KEY} = '{v}': PHASE read in ESO's sign",
                path.display()
            ));
            true
        }
    };
    let det = read_table(path, "IMAGING_DETECTOR_FT")?;
    let ext = "IMAGING_DETECTOR_FT";
    let names = det
        .column("REGNAME")
        .and_then(|c| c.strings())
        .ok_or_else(|| content(path, ext, Some("REGNAME"), "missing string column"))?
        .to_vec();
    let nreg = names.len();
    let polarization = match nreg {
        24 => Polarization::Combined,
        48 => Polarization::Split,
        n => {
            return Err(content(
                path,
                ext,
                None,
                format!("{n} regions (24 or 48 expected)"),
            ))
        }
    };
    let npol = polarization.count();
    let ints = |name: &str, repeat: usize| -> Result<Vec<i32>, CalibError> {
        Ok(column_f64(path, &det, name, repeat)?
            .iter()
            .map(|&x| x as i32)
            .collect())
    };
    let region = ints("REGION", 1)?;
    let detector = ints("DETECTOR", 1).unwrap_or_else(|_| vec![1; nreg]);
    let ports = ints("PORTS", 2)?;
    let correlation = ints("CORRELATION", 1).unwrap_or_else(|_| vec![0; nreg]);
    let center = column_f64(path, &det, "CENTER", 2).unwrap_or_else(|_| vec![0.0; 2 * nreg]);
    let detector: Vec<DetectorRegion> = (0..nreg)
        .map(|k| DetectorRegion {
            region: region[k],
            detector: detector[k],
            ports: [ports[2 * k], ports[2 * k + 1]],
            correlation: correlation[k],
            regname: names[k].trim().to_string(),
            center: [center[2 * k], center[2 * k + 1]],
        })
        .collect();
    let regions: Vec<RegionName> = detector
        .iter()
        .step_by(npol)
        .map(|r| parse_regname(&r.regname))
        .collect::<Result<_, _>>()
        .map_err(|m| content(path, ext, Some("REGNAME"), m))?;
    let wave = match polarization {
        Polarization::Combined => read_table_version(path, "OI_WAVELENGTH", 20),
        Polarization::Split => read_table_version(path, "OI_WAVELENGTH", 21),
    }
    .or_else(|_| read_table(path, "OI_WAVELENGTH"))?;
    let wavelengths_m = column_f64(path, &wave, "EFF_WAVE", 1)?;
    let bandwidths_m =
        column_f64(path, &wave, "EFF_BAND", 1).unwrap_or_else(|_| vec![0.0; wavelengths_m.len()]);
    let nwave = wavelengths_m.len();
    if nwave < 2 {
        return Err(content(
            path,
            "OI_WAVELENGTH",
            Some("EFF_WAVE"),
            "fewer than 2 channels",
        ));
    }
    let t = read_table(path, "P2VM_FT")?;
    if t.nrows() != nreg {
        return Err(content(
            path,
            "P2VM_FT",
            None,
            format!("{} rows, IMAGING_DETECTOR_FT has {nreg}", t.nrows()),
        ));
    }
    let pnames = t
        .column("REGNAME")
        .and_then(|c| c.strings())
        .ok_or_else(|| content(path, "P2VM_FT", Some("REGNAME"), "missing string column"))?;
    for (k, n) in pnames.iter().enumerate() {
        if n.trim() != detector[k].regname {
            return Err(content(
                path,
                "P2VM_FT",
                Some("REGNAME"),
                format!(
                    "row {}: {} where IMAGING_DETECTOR_FT has {}",
                    k + 1,
                    n.trim(),
                    detector[k].regname
                ),
            ));
        }
    }
    let tr = column_f64(path, &t, "TRANSMISSION", nwave * N_TEL)?;
    let co = column_f64(path, &t, "COHERENCE", nwave * N_BASE)?;
    let ph = column_f64(path, &t, "PHASE", nwave * N_BASE)?;
    let cm = column_f64(path, &t, "C MATRIX", nwave * N_BASE)
        .unwrap_or_else(|_| vec![0.0; nreg * nwave * N_BASE]);
    // A V2PM with a NaN or an infinity has no inverse, and the SVD that inverts it does not
    // stop on one (found by fuzzing, fuzz/regressions/p2vm/): such a product is corrupt.
    for (name, values, per_row) in [
        ("TRANSMISSION", &tr, nwave * N_TEL),
        ("COHERENCE", &co, nwave * N_BASE),
        ("PHASE", &ph, nwave * N_BASE),
    ] {
        if let Some(i) = values.iter().position(|x| !x.is_finite()) {
            return Err(content(
                path,
                "P2VM_FT",
                Some(name),
                format!(
                    "row {}, value {}: {} (a P2VM's coefficients are finite)",
                    i / per_row + 1,
                    i % per_row + 1,
                    values[i]
                ),
            ));
        }
    }
    for name in ["TRANSMISSION", "COHERENCE", "PHASE"] {
        if let Some(d) = t.dims(name) {
            let expect = if name == "TRANSMISSION" {
                N_TEL
            } else {
                N_BASE
            };
            if d != [nwave, expect] {
                return Err(content(
                    path,
                    "P2VM_FT",
                    Some(name),
                    format!("TDIM {d:?}, expected ({nwave},{expect})"),
                ));
            }
        }
    }
    let sign = if eso_convention { -1.0 } else { 1.0 };
    let mut coefficients = vec![vec![OutputCoefficients::default(); N_OUT]; nwave * npol];
    for rho in 0..nreg {
        let (r, pol) = (rho / npol, rho % npol);
        for j in 0..nwave {
            let c = &mut coefficients[j + nwave * pol][r];
            for tt in 0..N_TEL {
                c.transmission[tt] = tr[rho * nwave * N_TEL + tt * nwave + j];
            }
            for b in 0..N_BASE {
                let k = rho * nwave * N_BASE + b * nwave + j;
                c.coherence[b] = co[k];
                c.phase[b] = sign * ph[k];
                c.c_matrix[b] = cm[k];
            }
        }
    }
    let mut product = P2vmProduct {
        wavelengths_m,
        bandwidths_m,
        polarization,
        detector,
        regions,
        coefficients,
        nx: 1,
        dark_mean: None,
        dark_sigma: None,
        bad_pixels: None,
        gain_adu_per_e: header.gain(),
        eso_convention,
        notes,
    };
    if let (Ok(m), Ok(s)) = (
        read_table(path, "IMAGING_DATA_FT"),
        read_table(path, "IMAGING_ERR_FT"),
    ) {
        let npix_row = nwave * npol * N_OUT;
        let (mv, mr) = m
            .f64_values("PIX")
            .ok_or_else(|| content(path, "IMAGING_DATA_FT", Some("PIX"), "missing"))?;
        let (sv, sr) = s
            .f64_values("PIX")
            .ok_or_else(|| content(path, "IMAGING_ERR_FT", Some("PIX"), "missing"))?;
        if mr != sr || mr % npix_row != 0 || mv.len() != mr || sv.len() != sr {
            return Err(content(
                path,
                "IMAGING_DATA_FT",
                Some("PIX"),
                format!("{mr} pixels in one row: not a dark of {nwave} channels × {npol} polarization(s)"),
            ));
        }
        product.nx = mr / npix_row;
        product.dark_mean = Some(mv);
        product.dark_sigma = Some(sv);
        if let Ok(b) = read_table(path, "IMAGING_BADPIX_FT") {
            if let Some((bv, br)) = b.f64_values("PIX") {
                if br == mr {
                    product.bad_pixels = Some(bv.iter().map(|&x| x != 0.0).collect());
                }
            }
        }
    }
    Ok(product)
}
