//! The truth file of a simulation (`FILE.truth.fits`, DESIGN.md §6 and §10): what the simulator
//! knows that the recording does not say, in FITS binary tables.
//!
//! - `TRUTH_DIT`: per recorded DIT, `TIME` (µs), `ATM_PISTON` (4D, µm: turbulence + vibrations),
//!   `OPD` (6D, µm: disturbance + actuators as seen by the detector), `FLUX` (4D, photons/DIT),
//!   `U_PIEZO` (4D, rad: the double-precision piezo commands), and the core's own `SNR` (6D),
//!   `REF_PHI` (6D, rad), `U_GD` (4D, rad).
//! - `TRUTH_V2PM`: one row per channel and polarization, `V2PM` (24 × 16, TDIM), plus the
//!   background mean and variance per pixel in `TRUTH_BACKGROUND`.
//! - `TRUTH_MODEL`: the piezo taps (`TAPS`, 4 × 5 rad/V), with the turbulence parameters as
//!   keywords; `TRUTH_VISIBILITY`: the object's visibilities (`VIS_RE`, `VIS_IM`, channel ×
//!   baseline); `TRUTH_AR`: the AR(30) model (`V`, 30D) and Kalman gain (`GAIN`, 30D) the core's
//!   phase-delay controller ran with, one row per baseline, `NDIT` keyword.
//! - `TRUTH_TEXT`: the core's snapshot at the first recorded frame (`CORE_STATE`, TOML; what
//!   `replay --initial-state` restores), the core's and the simulation's configurations.

use super::scenario::Truth;
use crate::instrument::{N_OUT, N_UNK};
use crate::io::fits::{Column, ColumnData, Table};
use crate::io::KeyValue;

/// Width of a `TRUTH_TEXT` chunk: FITS strings are printable ASCII, so the TOML documents are
/// stored escaped (`\n` newline, `\s` space, `\\` backslash) in rows of this many characters.
const TEXT_WIDTH: usize = 4096;

fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            // FITS trims trailing spaces of a string: none may end a chunk.
            ' ' => out.push_str("\\s"),
            c if c.is_ascii() && !c.is_ascii_control() => out.push(c),
            c => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
        }
    }
    out
}

fn unescape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c != '\\' {
            out.push(c);
            continue;
        }
        match chars.next() {
            Some('n') => out.push('\n'),
            Some('s') => out.push(' '),
            Some('\\') => out.push('\\'),
            Some('u') => {
                let code: String = chars.by_ref().skip(1).take_while(|&c| c != '}').collect();
                if let Some(ch) = u32::from_str_radix(&code, 16).ok().and_then(char::from_u32) {
                    out.push(ch);
                }
            }
            Some(other) => out.push(other),
            None => {}
        }
    }
    out
}

/// The name of a truth table: a night log's truth file suffixes each with `_k` for exposure k.
fn table_name(base: &str, exposure: Option<usize>) -> String {
    match exposure {
        Some(k) => format!("{base}_{k}"),
        None => base.to_string(),
    }
}

/// True when `path` is a night log's truth file with the tables of exposure `k`.
pub fn has_exposure(path: &std::path::Path, k: usize) -> bool {
    crate::io::fits::read_table(path, &table_name("TRUTH_TEXT", Some(k))).is_ok()
}

/// Write exposure `k`'s tables of a night log's truth file `night_truth` as the truth file of a
/// single exposure at `out` (the `_k` suffixes dropped, `header` as its primary header), so
/// that an exposure extracted from the night is replayed against its truth as `simulate`'s
/// own exposures are. Returns the number of tables written; the night having no tables of
/// exposure `k` is an error.
///
/// # Errors
/// Reading `night_truth`, writing `out` (an existing file unless `force`).
pub fn extract_exposure(
    night_truth: &std::path::Path,
    k: usize,
    header: &crate::io::Header,
    out: &std::path::Path,
    force: bool,
) -> Result<usize, crate::io::IoError> {
    let suffix = format!("_{k}");
    let mut tables = vec![];
    for name in crate::io::fits::extension_names(night_truth)? {
        if let Some(base) = name
            .strip_suffix(&suffix)
            .filter(|b| b.starts_with("TRUTH_"))
        {
            let mut t = crate::io::fits::read_table(night_truth, &name)?;
            t.extname = base.to_string();
            tables.push(t);
        }
    }
    if tables.is_empty() {
        return Err(crate::io::IoError::File {
            file: night_truth.into(),
            message: format!("no truth tables of exposure {k}"),
        });
    }
    crate::io::fits::write_tables(out, header, &tables, force)?;
    Ok(tables.len())
}

/// Read one of the TOML documents of a truth file (`CORE_STATE`, `CORE_CONFIG`, `SIM_CONFIG`).
pub fn read_text(path: &std::path::Path, name: &str) -> Result<String, crate::io::IoError> {
    read_text_at(path, None, name)
}

/// [`read_text`] of exposure `k` of a night log's truth file (`Some(k)`), or of a single
/// exposure's (`None`).
pub fn read_text_at(
    path: &std::path::Path,
    exposure: Option<usize>,
    name: &str,
) -> Result<String, crate::io::IoError> {
    let text_table = table_name("TRUTH_TEXT", exposure);
    let table = crate::io::fits::read_table(path, &text_table)?;
    let missing =
        |c: &str| crate::io::IoError::content(path, &text_table, Some(c), "missing column");
    let names = table
        .column("NAME")
        .and_then(|c| c.strings())
        .ok_or_else(|| missing("NAME"))?;
    let texts = table
        .column("TEXT")
        .and_then(|c| c.strings())
        .ok_or_else(|| missing("TEXT"))?;
    let parts = table.f64_values("PART").ok_or_else(|| missing("PART"))?.0;
    let mut rows: Vec<(usize, &str)> = names
        .iter()
        .zip(texts)
        .zip(parts)
        .filter(|((n, _), _)| n.trim() == name)
        .map(|((_, t), p)| (p as usize, t.as_str()))
        .collect();
    if rows.is_empty() {
        return Err(crate::io::IoError::content(
            path,
            &text_table,
            Some("NAME"),
            format!("no {name} in the truth file"),
        ));
    }
    rows.sort_by_key(|r| r.0);
    // The escaped text has no spaces, so FITS's padding is removed by trimming.
    let joined: String = rows
        .iter()
        .map(|(_, t)| t.trim_end())
        .collect::<Vec<_>>()
        .concat();
    Ok(unescape(&joined))
}

fn f64_column(name: &str, unit: &str, values: Vec<f64>, repeat: usize) -> Column {
    Column::new(name, unit, ColumnData::F64 { values, repeat })
}

fn flat<const N: usize>(rows: &[[f64; N]]) -> Vec<f64> {
    rows.iter().flat_map(|r| r.iter().copied()).collect()
}

/// The truth as FITS tables.
pub fn truth_tables(truth: &Truth) -> Vec<Table> {
    let mut dit = Table::new("TRUTH_DIT")
        .with_column(Column::new(
            "TIME",
            "usec",
            ColumnData::I64 {
                values: truth.time_us.clone(),
                repeat: 1,
            },
        ))
        .with_column(f64_column(
            "ATM_PISTON",
            "um",
            flat(&truth.atmosphere_um),
            4,
        ))
        .with_column(f64_column("OPD", "um", flat(&truth.opd_um), 6))
        .with_column(f64_column("FLUX", "photon", flat(&truth.flux), 4))
        .with_column(f64_column("U_PIEZO", "rad", flat(&truth.u_piezo), 4))
        .with_column(f64_column("SNR", "", flat(&truth.snr), 6))
        .with_column(f64_column("REF_PHI", "rad", flat(&truth.ref_phi), 6))
        .with_column(f64_column("U_GD", "rad", flat(&truth.u_gd), 4));
    dit.set_keyword(
        "SEED",
        KeyValue::Int(truth.seed as i64),
        "noise and turbulence seed",
    );
    dit.set_keyword(
        "INSTSEED",
        KeyValue::Int(truth.instrument_seed as i64),
        "instrument seed",
    );

    let inst = &truth.instrument;
    let mut v2pm_values = Vec::with_capacity(truth.v2pm.len() * N_OUT * N_UNK);
    for m in &truth.v2pm {
        // Row-major (output, unknown), so that TDIM = (16, 24) reads as 24 rows of 16.
        for r in 0..N_OUT {
            for u in 0..N_UNK {
                v2pm_values.push(m[(r, u)]);
            }
        }
    }
    let nk = truth.v2pm.len();
    let mut v2pm = Table::new("TRUTH_V2PM")
        .with_column(Column::new(
            "CHANNEL",
            "",
            ColumnData::I32 {
                values: (0..nk).map(|k| (k % inst.nwave()) as i32).collect(),
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "POLARIZATION",
            "",
            ColumnData::I32 {
                values: (0..nk).map(|k| (k / inst.nwave()) as i32).collect(),
                repeat: 1,
            },
        ))
        .with_column(f64_column("V2PM", "", v2pm_values, N_OUT * N_UNK));
    v2pm.set_dims("V2PM", &[N_UNK, N_OUT]);

    let background = Table::new("TRUTH_BACKGROUND")
        .with_column(f64_column("MEAN", "adu", inst.background_mean.clone(), 1))
        .with_column(f64_column(
            "VARIANCE",
            "adu2",
            inst.background_var.clone(),
            1,
        ));

    let mut model = Table::new("TRUTH_MODEL").with_column(f64_column(
        "TAPS",
        "rad/V",
        flat(&truth.piezo_taps),
        5,
    ));
    model.set_keyword("NWAVE", KeyValue::Int(inst.nwave() as i64), "channels");
    if let Ok(sim) = toml::from_str::<super::scenario::SimConfig>(&truth.sim_config_toml) {
        let t = &sim.turbulence;
        model.set_keyword("TAU0", KeyValue::Float(t.tau0_ms), "[ms] coherence time");
        model.set_keyword(
            "LEVEL",
            KeyValue::Float(t.level_um2_hz),
            "[um2/Hz] OPD PSD at 6 ms",
        );
        model.set_keyword("F_LOW", KeyValue::Float(t.f_low_hz), "[Hz] flat below");
        model.set_keyword("F_HIGH", KeyValue::Float(t.f_high_hz), "[Hz] f^-4 above");
    }
    let mut ar = Table::new("TRUTH_AR")
        .with_column(f64_column(
            "V",
            "",
            truth.pd_ar.concat(),
            crate::config::AR_ORDER,
        ))
        .with_column(f64_column(
            "GAIN",
            "",
            truth.pd_gain.concat(),
            crate::config::AR_ORDER,
        ));
    ar.set_keyword(
        "NDIT",
        KeyValue::Int(truth.pd_n_dit as i64),
        "prediction horizon",
    );
    let vis = Table::new("TRUTH_VISIBILITY")
        .with_column(f64_column(
            "VIS_RE",
            "",
            truth.visibility.iter().map(|v| v.re).collect(),
            6,
        ))
        .with_column(f64_column(
            "VIS_IM",
            "",
            truth.visibility.iter().map(|v| v.im).collect(),
            6,
        ));

    let texts = [
        ("CORE_STATE", &truth.core_state_toml),
        ("CORE_CONFIG", &truth.core_config_toml),
        ("SIM_CONFIG", &truth.sim_config_toml),
    ];
    let (mut names, mut parts, mut chunks) = (vec![], vec![], vec![]);
    for (name, text) in texts {
        let escaped = escape(text);
        for (k, chunk) in escaped.as_bytes().chunks(TEXT_WIDTH).enumerate() {
            names.push(name.to_string());
            parts.push(k as i32);
            chunks.push(String::from_utf8_lossy(chunk).into_owned());
        }
    }
    let text = Table::new("TRUTH_TEXT")
        .with_column(Column::new(
            "NAME",
            "",
            ColumnData::Str {
                values: names,
                width: 16,
            },
        ))
        .with_column(Column::new(
            "PART",
            "",
            ColumnData::I32 {
                values: parts,
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "TEXT",
            "",
            ColumnData::Str {
                values: chunks,
                width: TEXT_WIDTH,
            },
        ));
    vec![dit, v2pm, background, model, vis, ar, text]
}

/// The instrument the simulator's core ran with, from a truth file (`TRUTH_V2PM`,
/// `TRUTH_BACKGROUND`), with the regions and wavelengths of the recording's `layout` and the
/// detector gain `gain_adu_per_e`. Replaying a simulated recording with it (and the core's
/// snapshot, `CORE_STATE`) reproduces the simulator's commands exactly.
///
/// # Errors
/// Missing tables or columns, or shapes that do not fit the layout, naming the file.
pub fn read_instrument(
    path: &std::path::Path,
    layout: &crate::io::Layout,
    gain_adu_per_e: f64,
) -> Result<crate::instrument::Instrument, crate::io::IoError> {
    read_instrument_at(path, None, layout, gain_adu_per_e)
}

/// [`read_instrument`] of exposure `k` of a night log's truth file (`Some(k)`), or of a single
/// exposure's (`None`).
///
/// # Errors
/// As [`read_instrument`].
pub fn read_instrument_at(
    path: &std::path::Path,
    exposure: Option<usize>,
    layout: &crate::io::Layout,
    gain_adu_per_e: f64,
) -> Result<crate::instrument::Instrument, crate::io::IoError> {
    use crate::instrument::{Instrument, V2pm};
    use crate::io::IoError;
    let (v2pm_name, bg_name) = (
        table_name("TRUTH_V2PM", exposure),
        table_name("TRUTH_BACKGROUND", exposure),
    );
    let v2pm_table = crate::io::fits::read_table(path, &v2pm_name)?;
    let (values, repeat) = v2pm_table
        .f64_values("V2PM")
        .ok_or_else(|| IoError::content(path, &v2pm_name, Some("V2PM"), "missing column"))?;
    let nk = layout.wavelengths_m.len() * layout.polarization.count();
    if repeat != N_OUT * N_UNK || values.len() != nk * repeat {
        return Err(IoError::content(
            path,
            &v2pm_name,
            Some("V2PM"),
            format!(
                "{} rows of {repeat} values, the recording needs {nk} of {}",
                values.len() / repeat.max(1),
                N_OUT * N_UNK
            ),
        ));
    }
    let v2pm: Vec<V2pm> = values
        .chunks_exact(repeat)
        .map(V2pm::from_row_slice)
        .collect();
    let bg = crate::io::fits::read_table(path, &bg_name)?;
    let col = |name: &str| {
        bg.f64_values(name)
            .map(|v| v.0)
            .ok_or_else(|| IoError::content(path, &bg_name, Some(name), "missing column"))
    };
    let (mean, var) = (col("MEAN")?, col("VARIANCE")?);
    if mean.len() != layout.npix() || var.len() != layout.npix() {
        return Err(IoError::content(
            path,
            &bg_name,
            Some("MEAN"),
            format!("{} pixels, the recording has {}", mean.len(), layout.npix()),
        ));
    }
    let regions = layout
        .outputs()
        .map_err(|e| IoError::content(path, "IMAGING_DETECTOR_FT", Some("REGNAME"), e))?;
    let inst = Instrument {
        wavelengths_m: layout.wavelengths_m.clone(),
        polarization: layout.polarization,
        nx: layout.nx,
        regions,
        gain_adu_per_e,
        bad_pixels: vec![false; mean.len()],
        background_mean: mean,
        background_var: var,
        v2pm,
    };
    inst.validate()
        .map_err(|e| IoError::content(path, &v2pm_name, None, e.to_string()))?;
    Ok(inst)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escape_round_trip() {
        let text = "a = 1\nb = \"x y\\z\"  \n[c]\nd = [1.0, 2.0]   \n";
        let e = escape(text);
        assert!(!e.contains(' ') && !e.contains('\n'));
        assert_eq!(unescape(&e), text);
    }
}
