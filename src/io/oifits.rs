//! OIFITS version 2 product of the π-modulation debiasing (DESIGN.md §5, §7 "Visibilities",
//! §10 "OIFITS"; Duvert et al. 2017, A&A 597, A8).
//!
//! [`write_oifits`] writes one file with, in this order (and [`write_oifits_with`] the same
//! with raw frames and cycles read a part at a time, [`PartSource`], not held in the product):
//!
//! - a primary header with the keywords OIFITS v2 requires of every file (`ORIGIN`, `DATE`,
//!   `DATE-OBS`, `CONTENT = 'OIFITS2'`, `TELESCOP`, `INSTRUME`, `OBSERVER`, `OBJECT`, `INSMODE`,
//!   `REFERENC`, `PROG_ID`, `PROCSOFT`, `OBSTECH`) plus `MJD-OBS`, `MJD-END` and the notes of the
//!   product as `HISTORY` cards;
//! - `OI_TARGET` (one target, `TARGET_ID = 1`), `OI_ARRAY` (`ARRNAME = 'VLTI'`, `FRAME =
//!   'GEOCENTRIC'`, `FOV`/`FOVTYPE` as v2 requires), `OI_WAVELENGTH` per polarization;
//! - per polarization and per kind of result, `OI_VIS`, `OI_VIS2`, `OI_T3` and `OI_FLUX`.
//!
//! GRAVITY FT conventions (the ESO product `vis_data.fits`, a version-1 file whose naming, not
//! revision, is followed, DESIGN.md §10): `INSNAME = 'GRAVITY_FT'` with `EXTVER = 20`, or
//! `'GRAVITY_FT_P1'`/`'GRAVITY_FT_P2'` with `EXTVER = 21/22` in split polarization (DESIGN.md
//! §7); `STA_INDEX` 100..103 for beams GV1..GV4; the complex coherent flux in `OI_VIS` as
//! `VISDATA` (and its error `VISERR`), single-precision complex (`C`) columns as the ESO file
//! has them, in the unit of the coherent fluxes ([`OifitsProduct::flux_unit`]: `e` when the
//! gain is known, [`OifitsProduct::to_electrons`], as replay always writes them).
//!
//! **Raw and debiased results** are told apart by `INSNAME` (DESIGN.md §11: OIFITS readers such
//! as PMOIRED merge the tables of one `INSNAME`), by `EXTVER` and by the keyword `VISKIND` in
//! every data table; each `INSNAME` has its own `OI_WAVELENGTH` (same channels, the `EXTVER` of
//! its tables):
//!
//! | kind | `INSNAME` (combined; split) | `EXTVER` | `VISKIND` | rows |
//! |---|---|---|---|---|
//! | debiased, whole exposure | `GRAVITY_FT`; `GRAVITY_FT_P1`, `_P2` | 20; 21, 22 | `DEBIASED_EXPOSURE` | one per baseline (triangle, telescope) |
//! | debiased, per cycle of four frames | `GRAVITY_FT_CYCLE`; `GRAVITY_FT_P1_CYCLE`, … | 120; 121, 122 | `DEBIASED_CYCLE` | one per cycle and baseline |
//! | raw, per science frame | `GRAVITY_FT_FRAME`; `GRAVITY_FT_P1_FRAME`, … | 220; 221, 222 | `RAW_FRAME` | one per frame and baseline |
//!
//! The debiased exposure keeps the ESO FT `EXTVER` so that a reader that looks for the FT at
//! EXTVER 20 finds the final result; it is absent when the exposure could not be debiased
//! ([`crate::analysis::debias::VisResult::exposure_note`], written as a `HISTORY` card).
//! Extra columns (allowed by OIFITS): `NDIT` (DITs averaged) in every data table, `SCI_FRAME`
//! (the science frame, or the first frame of the cycle) in the raw and cycle tables, and
//! `MOD_PHASE` (deg, the frame's modulation phase on the baseline) in the raw `OI_VIS`.
//!
//! Values: phases in degrees; `VISAMP`, `VIS2DATA`, `T3AMP` normalised by the fluxes (see
//! [`crate::analysis::debias`]); `OI_FLUX` holds the uncalibrated fluxes per telescope
//! (`CALSTAT = 'U'`, `FLUXDATA`/`FLUXERR`). `FLAG` is true where a value is not finite (one DIT
//! per frame gives NaN errors: those are flagged too). `MJD = MJD₀ + t/86400` with `t` the
//! time since the acquisition start and MJD₀ that start (`ESO PCR ACQ START`, which `TIME`
//! counts from; else `MJD-OBS`); `TIME` (kept by v2 for compatibility) is in seconds since
//! 0h UTC of the day of `DATE-OBS`. `UCOORD`/`VCOORD` (and `U1COORD`…`V2COORD`) are the
//! projected baselines at each row's `MJD` ([`crate::astro`]: `STAXYZ[STA_INDEX[1]] −
//! STAXYZ[STA_INDEX[0]]`; for `OI_T3` triangle ijk, (u1, v1) = baseline ij and (u2, v2) =
//! baseline jk) from `OI_ARRAY`'s `STAXYZ` ([W, S, U], from `ESO ISS CONF T{n}X/Y/Z`, else the
//! VLTI station table [`crate::astro::vlti_station_wsu`]), the target's RA/DEC and the site
//! (`ESO ISS GEOLAT/GEOLON/GEOELEV`, default Paranal); when a station's position or the
//! coordinates are unknown they are 0 and a `HISTORY` card says so. `OI_REVN` is 2 in every table except `OI_FLUX`, which is new in
//! OIFITS v2 and is at its first revision (`OI_REVN = 1`) as the standard defines it.

use crate::analysis::debias::{DebiasedVis, FrameVis, VisResult};
use crate::astro::{Geometry, Site};
use crate::geometry::{BASELINES, N_BASE, N_TEL, N_TRI, TRIANGLES};
use crate::instrument::Polarization;
use crate::io::fits::{Column, ColumnData, Table, TablesWriter};
use crate::io::recording::{Header, IoError, KeyValue, Keyword};
use num_complex::Complex;
use std::path::Path;

/// VLTI array centre (geocentric, m), as the ESO GRAVITY products give it in `OI_ARRAY`.
const VLTI_ARRAY_XYZ: [f64; 3] = [-5_483_173.0, 1_951_952.0, -2_668_147.0];

/// `STA_INDEX` of beam GV1 (the others follow), as in the ESO FT products.
pub const STA_INDEX_BASE: i16 = 100;

/// One telescope of the array.
#[derive(Debug, Clone, PartialEq)]
pub struct Station {
    /// Telescope name (`UT1`, `AT3`, ... or `T1` when unknown).
    pub tel_name: String,
    /// Station name (`U1`, `A0`, ...).
    pub sta_name: String,
    /// Station position relative to the array centre (m); zeros when unknown.
    pub staxyz_m: [f64; 3],
    /// Aperture diameter (m).
    pub diameter_m: f64,
}

/// Everything written into the OIFITS file.
#[derive(Debug, Clone, PartialEq)]
pub struct OifitsProduct {
    /// Target name (`OBJECT`, `OI_TARGET.TARGET`).
    pub target: String,
    /// Right ascension and declination of the target (deg, J2000), 0 when unknown.
    pub ra_dec_deg: (f64, f64),
    /// The four telescopes in beam order GV1..GV4.
    pub stations: Vec<Station>,
    /// Effective wavelengths of the FT channels (m).
    pub wavelengths_m: Vec<f64>,
    /// Bandwidths (m).
    pub bandwidths_m: Vec<f64>,
    /// MJD of the acquisition start (0 when unknown, with a note).
    pub mjd_start: f64,
    /// Polarization mode (split: one set of tables per polarization).
    pub polarization: Polarization,
    /// The visibilities.
    pub vis: VisResult,
    /// Unit of the coherent fluxes and fluxes (`TUNIT` of `VISDATA`, `FLUXDATA`): `e` or `adu`.
    pub flux_unit: String,
    /// The site (`ESO ISS GEOLAT/GEOLON/GEOELEV`, default Paranal).
    pub site: Site,
    /// Whether the projected baselines can be computed: every station's position and the
    /// target's RA/DEC known (else `UCOORD`… are 0, with a note).
    pub baselines_known: bool,
    /// Notes written as `HISTORY` cards (what is unknown, how values were obtained).
    pub notes: Vec<String>,
    /// Further primary-header keywords (e.g. the effective configuration).
    pub extra_keywords: Vec<Keyword>,
    /// The gain (ADU/e⁻) the fluxes were converted to electrons with
    /// ([`OifitsProduct::to_electrons`]), which frames and cycles given apart ([`Apart`]) are
    /// converted with as they are read; `None` while the product is in its unit of origin.
    pub gain_adu_per_e: Option<f64>,
}

/// Raw frames or debiased cycles of an [`OifitsProduct`] kept outside it: a long exposure's
/// wait in scratch files, not in memory (replay), and [`write_oifits_with`] reads them once per
/// table, plus once to count them, rather than holding them all.
pub trait PartSource<T> {
    /// Calls `each` with every item, in order, in parts of any size, and passes on the first
    /// error. The items are in the unit of [`OifitsProduct::from_header`] (`each` may convert
    /// them in place).
    fn for_each_part(
        &mut self,
        each: &mut dyn FnMut(&mut [T]) -> Result<(), IoError>,
    ) -> Result<(), IoError>;
}

/// Nothing given apart.
pub struct NoParts;

impl<T> PartSource<T> for NoParts {
    fn for_each_part(
        &mut self,
        _each: &mut dyn FnMut(&mut [T]) -> Result<(), IoError>,
    ) -> Result<(), IoError> {
        Ok(())
    }
}

/// What [`write_oifits_with`] reads apart from the product: the frames and cycles that come
/// before `product.vis.frames` and `product.vis.cycles`.
pub struct Apart<'a> {
    /// Raw frames.
    pub frames: &'a mut dyn PartSource<FrameVis>,
    /// Debiased cycles.
    pub cycles: &'a mut dyn PartSource<DebiasedVis>,
}

/// Frames or cycles made into a table at a time (the part a [`PartSource`] gives is cut to
/// this): the raw OI_VIS rows of 64 frames take about 140 kB.
const TABLE_PART: usize = 64;

impl OifitsProduct {
    /// A product from a recording's primary header: target from `OBJECT` (or `ESO OBS TARG
    /// NAME`), stations from `ESO ISS CONF STATION1..4` and `T{n}NAME`, positions from
    /// `ESO ISS CONF T{n}X/Y/Z` when all are present, the MJD from `MJD-OBS`, RA/DEC from `RA`,
    /// `DEC`. What is missing is replaced (zeros, `UNKNOWN`) and noted.
    pub fn from_header(
        header: &Header,
        wavelengths_m: &[f64],
        bandwidths_m: &[f64],
        polarization: Polarization,
        vis: VisResult,
        flux_unit: &str,
    ) -> OifitsProduct {
        let mut notes = Vec::new();
        let target = header
            .string("OBJECT")
            .or_else(|| header.string("ESO OBS TARG NAME"))
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty())
            .unwrap_or_else(|| {
                notes.push("target name unknown (no OBJECT in the recording)".into());
                "UNKNOWN".into()
            });
        let mut positions_known = true;
        let mut from_table = false;
        let stations: Vec<Station> = (1..=N_TEL)
            .map(|n| {
                let sta_name = header
                    .string(&format!("ESO ISS CONF STATION{n}"))
                    .map(|s| s.trim().to_string())
                    .unwrap_or_else(|| format!("S{n}"));
                let tel_name = header
                    .string(&format!("ESO ISS CONF T{n}NAME"))
                    .map(|s| s.trim().to_string())
                    .unwrap_or_else(|| format!("T{n}"));
                let xyz = ["X", "Y", "Z"].map(|a| header.float(&format!("ESO ISS CONF T{n}{a}")));
                let staxyz_m = if xyz.iter().all(|v| v.is_some_and(f64::is_finite)) {
                    xyz.map(|v| v.unwrap_or(0.0))
                } else if let Some(p) = crate::astro::vlti_station_wsu(&sta_name) {
                    from_table = true;
                    p
                } else {
                    positions_known = false;
                    [0.0; 3]
                };
                let u = format!("{tel_name} {sta_name}").to_ascii_uppercase();
                let diameter_m = if u.starts_with("UT") || sta_name.starts_with('U') {
                    8.0
                } else {
                    1.8
                };
                Station {
                    tel_name,
                    sta_name,
                    staxyz_m,
                    diameter_m,
                }
            })
            .collect();
        if (1..=N_TEL).any(|n| header.string(&format!("ESO ISS CONF STATION{n}")).is_none()) {
            notes.push(
                "station names unknown (ESO ISS CONF STATION1..4 missing): S1..S4, 1.8 m".into(),
            );
        }
        if !positions_known {
            notes.push(
                "station positions unknown (ESO ISS CONF T1X..T4Z missing and a station not in \
                 the VLTI station table): STAXYZ = 0"
                    .into(),
            );
        } else if from_table {
            notes.push(
                "station positions of named stations from ESO's VLTI station table (ESO ISS CONF \
                 T1X..T4Z missing)"
                    .into(),
            );
        }
        // TIME counts from `ESO PCR ACQ START`, so that is the MJD of t = 0; MJD-OBS (the
        // exposure's start, close to it) when it is absent.
        let acq_start = header.string("ESO PCR ACQ START").and_then(iso_to_mjd);
        let mjd_start = match (acq_start, header.float("MJD-OBS")) {
            (Some(m), _) => m,
            (None, Some(m)) if m.is_finite() && m > 0.0 => m,
            _ => {
                notes.push(
                    "MJD of the acquisition start unknown (no ESO PCR ACQ START or MJD-OBS): MJD \
                     counts from 0"
                        .into(),
                );
                0.0
            }
        };
        let (ra_dec_deg, coords_known) = match (header.float("RA"), header.float("DEC")) {
            (Some(r), Some(d)) if r.is_finite() && d.is_finite() => ((r, d), true),
            _ => {
                notes.push("target coordinates unknown (no RA/DEC): 0".into());
                ((0.0, 0.0), false)
            }
        };
        let site = Site::from_header(header);
        let baselines_known = positions_known && coords_known;
        let mut extra_keywords = Vec::new();
        for k in ["TELESCOP", "OBSERVER", "ESO OBS PROG ID"] {
            if let Some(v) = header.get(k) {
                extra_keywords.push(Keyword {
                    name: k.into(),
                    value: v.clone(),
                    comment: String::new(),
                });
            }
        }
        OifitsProduct {
            target,
            ra_dec_deg,
            stations,
            wavelengths_m: wavelengths_m.to_vec(),
            bandwidths_m: bandwidths_m.to_vec(),
            mjd_start,
            polarization,
            vis,
            flux_unit: flux_unit.to_string(),
            site,
            baselines_known,
            notes,
            extra_keywords,
            gain_adu_per_e: None,
        }
    }

    /// Coherent fluxes and fluxes (`VISDATA`, `VISERR`, `FLUXDATA`, `FLUXERR`) from ADU to
    /// electrons, `e = ADU / gain` (DESIGN.md §10 "Files and units"), and `flux_unit = "e"`.
    /// Normalised quantities (`VISAMP`, `VIS2DATA`, phases) do not change. A gain that is not
    /// finite and positive leaves the product in ADU.
    pub fn to_electrons(mut self, gain_adu_per_e: f64) -> OifitsProduct {
        if !(gain_adu_per_e.is_finite() && gain_adu_per_e > 0.0) || self.flux_unit == "e" {
            return self;
        }
        let g = gain_adu_per_e;
        for f in &mut self.vis.frames {
            frame_to_electrons(f, g);
        }
        for d in self.vis.cycles.iter_mut().chain(self.vis.exposure.as_mut()) {
            debiased_to_electrons(d, g);
        }
        self.flux_unit = "e".into();
        self.gain_adu_per_e = Some(g);
        self
    }

    /// The geometry of the projected baselines, when it is known.
    pub fn geometry(&self) -> Option<Geometry> {
        self.baselines_known.then(|| Geometry {
            ra_dec_deg: self.ra_dec_deg,
            site: self.site,
            staxyz_wsu: self.stations.iter().map(|s| s.staxyz_m).collect(),
        })
    }
}

/// A raw frame's coherent fluxes and fluxes from ADU to electrons (their variances by `g²`).
fn frame_to_electrons(f: &mut FrameVis, g: f64) {
    f.gamma_mean.iter_mut().for_each(|x| *x /= g);
    f.gamma_var.iter_mut().for_each(|x| *x /= g * g);
    f.flux_mean.iter_mut().for_each(|x| *x /= g);
    f.flux_var.iter_mut().for_each(|x| *x /= g * g);
}

/// A debiased result's coherent fluxes and fluxes, and their errors, from ADU to electrons.
fn debiased_to_electrons(d: &mut DebiasedVis, g: f64) {
    d.gamma.iter_mut().for_each(|x| *x /= g);
    d.gamma_err.iter_mut().for_each(|x| *x /= g);
    d.flux.iter_mut().for_each(|x| *x /= g);
    d.flux_err.iter_mut().for_each(|x| *x /= g);
}

/// Which result a set of data tables holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Exposure,
    Cycle,
    Raw,
}

impl Kind {
    fn extver_base(self) -> i64 {
        match self {
            Kind::Exposure => 20,
            Kind::Cycle => 120,
            Kind::Raw => 220,
        }
    }
    /// Suffix of `INSNAME` (DESIGN.md §11: readers must not merge exposure, cycle and frame).
    fn ins_suffix(self) -> &'static str {
        match self {
            Kind::Exposure => "",
            Kind::Cycle => "_CYCLE",
            Kind::Raw => "_FRAME",
        }
    }
    fn name(self) -> &'static str {
        match self {
            Kind::Exposure => "DEBIASED_EXPOSURE",
            Kind::Cycle => "DEBIASED_CYCLE",
            Kind::Raw => "RAW_FRAME",
        }
    }
}

/// One row-set of the data tables: a frame, a cycle or the exposure, seen uniformly.
struct Record<'a> {
    time_s: f64,
    int_time_s: f64,
    n_dit: usize,
    sci_frame: Option<u64>,
    mod_phase: Option<&'a [f64; N_BASE]>,
    gamma: &'a [Complex<f64>],
    gamma_err: Vec<f64>,
    vis_amp: &'a [f64],
    vis_amp_err: &'a [f64],
    vis_phi: &'a [f64],
    vis_phi_err: &'a [f64],
    vis2: &'a [f64],
    vis2_err: &'a [f64],
    t3_amp: &'a [f64],
    t3_amp_err: &'a [f64],
    t3_phi: &'a [f64],
    t3_phi_err: &'a [f64],
    flux: &'a [f64],
    flux_err: Vec<f64>,
}

fn frame_record(f: &FrameVis) -> Record<'_> {
    let n = f.n_dit as f64;
    let sem = |v: &f64| {
        if f.n_dit >= 2 {
            (v / n).sqrt()
        } else {
            f64::NAN
        }
    };
    Record {
        time_s: f.time_s,
        int_time_s: f.int_time_s,
        n_dit: f.n_dit,
        sci_frame: Some(f.science_frame),
        mod_phase: Some(&f.modulation_phase),
        gamma: &f.gamma_mean,
        gamma_err: f.gamma_var.iter().map(sem).collect(),
        vis_amp: &f.vis_amp,
        vis_amp_err: &f.vis_amp_err,
        vis_phi: &f.vis_phi,
        vis_phi_err: &f.vis_phi_err,
        vis2: &f.vis2,
        vis2_err: &f.vis2_err,
        t3_amp: &f.t3_amp,
        t3_amp_err: &f.t3_amp_err,
        t3_phi: &f.t3_phi,
        t3_phi_err: &f.t3_phi_err,
        flux: &f.flux_mean,
        flux_err: f.flux_var.iter().map(sem).collect(),
    }
}

fn debiased_record(d: &DebiasedVis, cycle: bool) -> Record<'_> {
    Record {
        time_s: d.time_s,
        int_time_s: d.int_time_s,
        n_dit: d.n_dit,
        sci_frame: cycle.then_some(d.first_frame),
        mod_phase: None,
        gamma: &d.gamma,
        gamma_err: d.gamma_err.clone(),
        vis_amp: &d.vis_amp,
        vis_amp_err: &d.vis_amp_err,
        vis_phi: &d.vis_phi,
        vis_phi_err: &d.vis_phi_err,
        vis2: &d.vis2,
        vis2_err: &d.vis2_err,
        t3_amp: &d.t3_amp,
        t3_amp_err: &d.t3_amp_err,
        t3_phi: &d.t3_phi,
        t3_phi_err: &d.t3_phi_err,
        flux: &d.flux,
        flux_err: d.flux_err.clone(),
    }
}

/// Write `product` as an OIFITS v2 file, atomically; an existing `path` is not overwritten
/// unless `force`.
pub fn write_oifits(path: &Path, product: &OifitsProduct, force: bool) -> Result<(), IoError> {
    let apart = Apart {
        frames: &mut NoParts,
        cycles: &mut NoParts,
    };
    write_oifits_with(path, product, apart, force)
}

/// [`write_oifits`] with raw frames and cycles given apart: `earlier.frames`, then
/// `product.vis.frames`, make the raw tables, and `earlier.cycles`, then `product.vis.cycles`,
/// the cycles' tables. What `earlier` gives is converted to electrons as `product` was
/// ([`OifitsProduct::gain_adu_per_e`]) and held a part at a time, so the memory those tables
/// take does not grow with their rows.
pub fn write_oifits_with(
    path: &Path,
    product: &OifitsProduct,
    earlier: Apart<'_>,
    force: bool,
) -> Result<(), IoError> {
    let p = product;
    let nwave = p.vis.nwave;
    let npol = p.polarization.count();
    let bad = |ext: &str, m: String| IoError::content(path, ext, None, m);
    if p.vis.npol != npol {
        return Err(bad(
            "OI_VIS",
            format!(
                "the visibilities have {} polarizations, the {:?} mode {npol}",
                p.vis.npol, p.polarization
            ),
        ));
    }
    if nwave == 0 || p.wavelengths_m.len() != nwave || p.bandwidths_m.len() != nwave {
        return Err(bad(
            "OI_WAVELENGTH",
            format!(
                "{} wavelengths and {} bandwidths for {nwave} channels",
                p.wavelengths_m.len(),
                p.bandwidths_m.len()
            ),
        ));
    }
    if let Some(l) = p
        .wavelengths_m
        .iter()
        .chain(&p.bandwidths_m)
        .find(|l| !(l.is_finite() && **l > 0.0))
    {
        return Err(bad(
            "OI_WAVELENGTH",
            format!("wavelength or bandwidth {l} m is not finite and positive"),
        ));
    }
    if p.stations.len() != N_TEL {
        return Err(bad(
            "OI_ARRAY",
            format!("{} stations where the FT has {N_TEL}", p.stations.len()),
        ));
    }
    if !p.mjd_start.is_finite() || p.mjd_start < 0.0 {
        return Err(bad(
            "primary header",
            format!("MJD {} is not a date", p.mjd_start),
        ));
    }
    let date_obs = mjd_to_iso(p.mjd_start);
    let day0 = p.mjd_start.floor();
    let ins: Vec<(String, i64)> = match p.polarization {
        Polarization::Combined => vec![("GRAVITY_FT".into(), 0)],
        Polarization::Split => vec![("GRAVITY_FT_P1".into(), 1), ("GRAVITY_FT_P2".into(), 2)],
    };
    let mut history: Vec<String> = p.notes.clone();
    let geometry = p.geometry();
    if geometry.is_none() {
        history.push(
            "UCOORD/VCOORD/U1COORD..V2COORD = 0: projected baselines unknown (station positions \
             or target coordinates missing)"
                .into(),
        );
    }
    if let Some(n) = &p.vis.exposure_note {
        history.push(format!("no debiased exposure (EXTVER 20): {n}"));
    }
    history.extend(p.vis.notes.iter().cloned());
    // Every raw frame and cycle, `earlier`'s converted to the product's unit, in parts of
    // TABLE_PART.
    let gain = p.gain_adu_per_e;
    let Apart {
        frames: earlier_frames,
        cycles: earlier_cycles,
    } = earlier;
    let to_e = |f: &mut FrameVis| {
        if let Some(g) = gain {
            frame_to_electrons(f, g)
        }
    };
    let mut frame_parts = |each: &mut dyn FnMut(&[FrameVis]) -> Result<(), IoError>| {
        table_parts(earlier_frames, &to_e, &p.vis.frames, each)
    };
    let to_e = |d: &mut DebiasedVis| {
        if let Some(g) = gain {
            debiased_to_electrons(d, g)
        }
    };
    let mut cycle_parts = |each: &mut dyn FnMut(&[DebiasedVis]) -> Result<(), IoError>| {
        table_parts(earlier_cycles, &to_e, &p.vis.cycles, each)
    };
    // How many frames and cycles, the earliest and latest row, and the end of the last frame.
    let mjd = |time_s: f64| p.mjd_start + time_s / 86400.0;
    let mut span = (f64::INFINITY, f64::NEG_INFINITY);
    let mut seen = |time_s: f64| span = (span.0.min(mjd(time_s)), span.1.max(mjd(time_s)));
    let (mut n_frames, mut n_cycles) = (0, 0);
    let mut last_end_s = None;
    frame_parts(&mut |part| {
        n_frames += part.len();
        for f in part {
            seen(f.time_s);
            last_end_s = Some(f.time_s + 0.5 * f.int_time_s);
        }
        Ok(())
    })?;
    cycle_parts(&mut |part| {
        n_cycles += part.len();
        part.iter().for_each(|d| seen(d.time_s));
        Ok(())
    })?;
    let exposure: Vec<Record> = p
        .vis
        .exposure
        .iter()
        .map(|d| debiased_record(d, false))
        .collect();
    exposure.iter().for_each(|r| seen(r.time_s));
    let mjd_end = last_end_s.map_or(p.mjd_start, |t| p.mjd_start + t / 86400.0);
    // The pointing of every row from ERFA at the first and last of them.
    let (first, last) = span;
    let track = geometry
        .as_ref()
        .filter(|_| first <= last)
        .map(|g| crate::astro::PointingTrack::new(g, first, last));
    let ctx = Ctx {
        nwave,
        nk: nwave * npol,
        date_obs: date_obs.clone(),
        mjd0: p.mjd_start,
        day0,
        flux_unit: p.flux_unit.clone(),
        geometry,
        track,
    };
    let header = primary_header(p, &date_obs, mjd_end, &history);
    // Each table is written as soon as it is made and then dropped, and the frames' and cycles'
    // tables a part at a time: the raw visibilities of a long exposure are several MB per table.
    let mut w = TablesWriter::create(path, &header, force)?;
    w.write(&target_table(p))?;
    w.write(&array_table(p))?;
    let present = [
        (Kind::Exposure, !exposure.is_empty()),
        (Kind::Cycle, n_cycles > 0),
        (Kind::Raw, n_frames > 0),
    ];
    // One OI_WAVELENGTH per INSNAME, with the EXTVER of the tables that refer to it.
    for (kind, _) in present.iter().filter(|(_, there)| *there) {
        for (name, off) in &ins {
            let insname = format!("{name}{}", kind.ins_suffix());
            w.write(&wavelength_table(p, &insname, kind.extver_base() + off))?;
        }
    }
    let tables = Tables {
        ctx: &ctx,
        ins: &ins,
        path,
    };
    if !exposure.is_empty() {
        let n = exposure.len();
        tables.write(&mut w, Kind::Exposure, n, &mut |each| each(&exposure))?;
    }
    if n_cycles > 0 {
        tables.write(&mut w, Kind::Cycle, n_cycles, &mut |each| {
            cycle_parts(&mut |part| {
                let recs: Vec<Record> = part.iter().map(|d| debiased_record(d, true)).collect();
                each(&recs)
            })
        })?;
    }
    if n_frames > 0 {
        tables.write(&mut w, Kind::Raw, n_frames, &mut |each| {
            frame_parts(&mut |part| {
                let recs: Vec<Record> = part.iter().map(frame_record).collect();
                each(&recs)
            })
        })?;
    }
    w.finish()
}

/// `earlier`'s items, each converted by `convert`, then `held`, to `each` in parts of
/// [`TABLE_PART`].
fn table_parts<T>(
    earlier: &mut dyn PartSource<T>,
    convert: &dyn Fn(&mut T),
    held: &[T],
    each: &mut dyn FnMut(&[T]) -> Result<(), IoError>,
) -> Result<(), IoError> {
    earlier.for_each_part(&mut |part| {
        part.iter_mut().for_each(convert);
        part.chunks(TABLE_PART).try_for_each(&mut *each)
    })?;
    held.chunks(TABLE_PART).try_for_each(each)
}

/// The rows of one kind of result, given in parts: `parts(each)` calls `each` with every part.
type RecordParts<'p> =
    dyn FnMut(&mut dyn FnMut(&[Record]) -> Result<(), IoError>) -> Result<(), IoError> + 'p;

/// Writes the data tables of each kind of result.
struct Tables<'a> {
    ctx: &'a Ctx,
    /// `INSNAME` and `EXTVER` offset per polarization.
    ins: &'a [(String, i64)],
    /// The file, for errors.
    path: &'a Path,
}

impl Tables<'_> {
    /// `OI_VIS`, `OI_VIS2`, `OI_T3` and `OI_FLUX` of `kind` per polarization, each table from
    /// every part of `parts` in turn (one pass over them per table), which must give the
    /// `n_records` counted before the file's header was written.
    fn write(
        &self,
        w: &mut TablesWriter,
        kind: Kind,
        n_records: usize,
        parts: &mut RecordParts,
    ) -> Result<(), IoError> {
        type MakeTable = fn(&Ctx, Kind, &[Record], usize) -> Table;
        let makers: [MakeTable; 4] = [
            Ctx::vis_table,
            Ctx::vis2_table,
            Ctx::t3_table,
            Ctx::flux_table,
        ];
        for (pol, (name, off)) in self.ins.iter().enumerate() {
            for make in makers {
                let mut given = 0;
                parts(&mut |recs| {
                    let begun = given > 0;
                    given += recs.len();
                    let mut t = make(self.ctx, kind, recs, pol);
                    t.set_keyword(
                        "INSNAME",
                        KeyValue::Str(format!("{name}{}", kind.ins_suffix())),
                        "Instrument name",
                    );
                    t.set_keyword("EXTVER", KeyValue::Int(kind.extver_base() + off), "");
                    t.set_keyword(
                        "VISKIND",
                        KeyValue::Str(kind.name().into()),
                        "raw per science frame or pi-modulation debiased",
                    );
                    if begun {
                        w.append(&t)
                    } else {
                        w.begin(&t)
                    }
                })?;
                if given != n_records {
                    // A scratch file changed between two passes over it.
                    return Err(IoError::content(
                        self.path,
                        kind.name(),
                        None,
                        format!("{given} rows given where {n_records} were counted"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// What every data table needs.
struct Ctx {
    nwave: usize,
    nk: usize,
    date_obs: String,
    mjd0: f64,
    day0: f64,
    flux_unit: String,
    geometry: Option<Geometry>,
    /// The pointing over the rows ([`crate::astro::PointingTrack`]), with `geometry`.
    track: Option<crate::astro::PointingTrack>,
}

fn col(name: &str, unit: &str, data: ColumnData) -> Column {
    Column::new(name, unit, data)
}

fn f64s(values: Vec<f64>, repeat: usize) -> ColumnData {
    ColumnData::F64 { values, repeat }
}

fn i16s(values: Vec<i16>, repeat: usize) -> ColumnData {
    ColumnData::I16 { values, repeat }
}

fn kw(name: &str, value: KeyValue, comment: &str) -> Keyword {
    Keyword {
        name: name.into(),
        value,
        comment: comment.into(),
    }
}

impl Ctx {
    /// Channel slice of row-set `v` (per `(x, k)` with `nk` channels) for item `x`, pol `pol`.
    fn chan<'a, T>(&self, v: &'a [T], x: usize, pol: usize) -> &'a [T] {
        let s = x * self.nk + pol * self.nwave;
        &v[s..s + self.nwave]
    }

    fn common(&self, extname: &str, revn: i64) -> Table {
        let mut t = Table::new(extname);
        t.set_keyword(
            "OI_REVN",
            KeyValue::Int(revn),
            "Revision number of the table",
        );
        t.set_keyword(
            "DATE-OBS",
            KeyValue::Str(self.date_obs.clone()),
            "UTC start of the exposure",
        );
        t.set_keyword("ARRNAME", KeyValue::Str("VLTI".into()), "Array name");
        t.set_keyword(
            "NWAVE",
            KeyValue::Int(self.nwave as i64),
            "Spectral channels",
        );
        t
    }

    /// Time columns for `rows` rows per record.
    fn times(&self, recs: &[Record], rows: usize, with_time: bool) -> Vec<Column> {
        let each = |f: &dyn Fn(&Record) -> f64| -> Vec<f64> {
            recs.iter()
                .flat_map(|r| std::iter::repeat_n(f(r), rows))
                .collect()
        };
        let mut c = vec![col("TARGET_ID", "", i16s(vec![1; recs.len() * rows], 1))];
        if with_time {
            c.push(col(
                "TIME",
                "s",
                f64s(each(&|r| (self.mjd0 - self.day0) * 86400.0 + r.time_s), 1),
            ));
        }
        c.push(col(
            "MJD",
            "day",
            f64s(each(&|r| self.mjd0 + r.time_s / 86400.0), 1),
        ));
        c.push(col("INT_TIME", "s", f64s(each(&|r| r.int_time_s), 1)));
        c
    }

    /// Extra columns `NDIT` and (raw, cycle) `SCI_FRAME`.
    fn extras(&self, kind: Kind, recs: &[Record], rows: usize) -> Vec<Column> {
        let mut c = vec![col(
            "NDIT",
            "",
            ColumnData::I32 {
                values: recs
                    .iter()
                    .flat_map(|r| std::iter::repeat_n(r.n_dit as i32, rows))
                    .collect(),
                repeat: 1,
            },
        )];
        if kind != Kind::Exposure {
            c.push(col(
                "SCI_FRAME",
                "",
                ColumnData::I64 {
                    values: recs
                        .iter()
                        .flat_map(|r| std::iter::repeat_n(r.sci_frame.unwrap_or(0) as i64, rows))
                        .collect(),
                    repeat: 1,
                },
            ));
        }
        c
    }

    /// Projected baselines (m) of each record's mid-time for the station pairs `pairs`
    /// (`STA_INDEX[0]`, `STA_INDEX[1]`): `names[2p]`/`names[2p+1]` hold u/v of pair p (one
    /// pair for `OI_VIS`, two for `OI_T3`), `items` rows per record; 0 when unknown.
    fn uv_columns(
        &self,
        names: &[&str],
        recs: &[Record],
        items: &[Vec<(usize, usize)>],
    ) -> Vec<Column> {
        let npair = names.len() / 2;
        let mut cols: Vec<Vec<f64>> = vec![Vec::with_capacity(recs.len() * items.len()); 2 * npair];
        for r in recs {
            let pointing = self.track.map(|t| t.at(self.mjd0 + r.time_s / 86400.0));
            for pairs in items {
                for (p, &(i, j)) in pairs.iter().enumerate() {
                    let [u, v, _] = match (&self.geometry, pointing) {
                        (Some(g), Some((ha, dec))) => g.uvw_at(ha, dec, i, j),
                        _ => [0.0; 3],
                    };
                    cols[2 * p].push(u);
                    cols[2 * p + 1].push(v);
                }
            }
        }
        names
            .iter()
            .zip(cols)
            .map(|(nm, v)| col(nm, "m", f64s(v, 1)))
            .collect()
    }

    fn vis_table(&self, kind: Kind, recs: &[Record], pol: usize) -> Table {
        let nw = self.nwave;
        let mut t = self.common("OI_VIS", 2);
        t.set_keyword(
            "AMPTYP",
            KeyValue::Str("absolute".into()),
            "VISAMP normalised by sqrt(F_i F_j)",
        );
        t.set_keyword("PHITYP", KeyValue::Str("absolute".into()), "");
        let (mut visdata, mut viserr) = (Vec::new(), Vec::new());
        let (mut amp, mut amperr, mut phi, mut phierr, mut flag) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut sta = Vec::new();
        let mut modp = Vec::new();
        for r in recs {
            for (b, &(i, j)) in BASELINES.iter().enumerate() {
                let g = self.chan(r.gamma, b, pol);
                let ge = self.chan(&r.gamma_err, b, pol);
                let a = self.chan(r.vis_amp, b, pol);
                let ae = self.chan(r.vis_amp_err, b, pol);
                let ph = self.chan(r.vis_phi, b, pol);
                let pe = self.chan(r.vis_phi_err, b, pol);
                for c in 0..nw {
                    visdata.push(Complex::new(g[c].re as f32, g[c].im as f32));
                    // Error per quadrature (circular scatter).
                    let e = (ge[c] / std::f64::consts::SQRT_2) as f32;
                    viserr.push(Complex::new(e, e));
                    amp.push(a[c]);
                    amperr.push(ae[c]);
                    phi.push(ph[c].to_degrees());
                    phierr.push(pe[c].to_degrees());
                    flag.push(
                        r.n_dit == 0
                            || ![g[c].re, g[c].im, a[c], ae[c], ph[c], pe[c]]
                                .iter()
                                .all(|x| x.is_finite()),
                    );
                }
                sta.extend([STA_INDEX_BASE + i as i16, STA_INDEX_BASE + j as i16]);
                if let Some(m) = r.mod_phase {
                    modp.push(m[b].to_degrees());
                }
            }
        }
        let mut cols = self.times(recs, N_BASE, true);
        cols.push(col(
            "VISDATA",
            &self.flux_unit,
            ColumnData::C32 {
                values: visdata,
                repeat: nw,
            },
        ));
        cols.push(col(
            "VISERR",
            &self.flux_unit,
            ColumnData::C32 {
                values: viserr,
                repeat: nw,
            },
        ));
        cols.push(col("VISAMP", "", f64s(amp, nw)));
        cols.push(col("VISAMPERR", "", f64s(amperr, nw)));
        cols.push(col("VISPHI", "deg", f64s(phi, nw)));
        cols.push(col("VISPHIERR", "deg", f64s(phierr, nw)));
        cols.extend(self.uv_columns(&["UCOORD", "VCOORD"], recs, &baseline_pairs()));
        cols.push(col("STA_INDEX", "", i16s(sta, 2)));
        cols.push(col(
            "FLAG",
            "",
            ColumnData::Bool {
                values: flag,
                repeat: nw,
            },
        ));
        cols.extend(self.extras(kind, recs, N_BASE));
        if kind == Kind::Raw {
            cols.push(col("MOD_PHASE", "deg", f64s(modp, 1)));
        }
        t.columns = cols;
        t
    }

    fn vis2_table(&self, kind: Kind, recs: &[Record], pol: usize) -> Table {
        let nw = self.nwave;
        let mut t = self.common("OI_VIS2", 2);
        let (mut v2, mut v2e, mut flag, mut sta) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in recs {
            for (b, &(i, j)) in BASELINES.iter().enumerate() {
                let a = self.chan(r.vis2, b, pol);
                let e = self.chan(r.vis2_err, b, pol);
                for c in 0..nw {
                    v2.push(a[c]);
                    v2e.push(e[c]);
                    flag.push(r.n_dit == 0 || !(a[c].is_finite() && e[c].is_finite()));
                }
                sta.extend([STA_INDEX_BASE + i as i16, STA_INDEX_BASE + j as i16]);
            }
        }
        let mut cols = self.times(recs, N_BASE, true);
        cols.push(col("VIS2DATA", "", f64s(v2, nw)));
        cols.push(col("VIS2ERR", "", f64s(v2e, nw)));
        cols.extend(self.uv_columns(&["UCOORD", "VCOORD"], recs, &baseline_pairs()));
        cols.push(col("STA_INDEX", "", i16s(sta, 2)));
        cols.push(col(
            "FLAG",
            "",
            ColumnData::Bool {
                values: flag,
                repeat: nw,
            },
        ));
        cols.extend(self.extras(kind, recs, N_BASE));
        t.columns = cols;
        t
    }

    fn t3_table(&self, kind: Kind, recs: &[Record], pol: usize) -> Table {
        let nw = self.nwave;
        let mut t = self.common("OI_T3", 2);
        let (mut amp, mut ampe, mut phi, mut phie, mut flag, mut sta) = (
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
        );
        for r in recs {
            for (tri, &(i, j, k)) in TRIANGLES.iter().enumerate() {
                let a = self.chan(r.t3_amp, tri, pol);
                let ae = self.chan(r.t3_amp_err, tri, pol);
                let ph = self.chan(r.t3_phi, tri, pol);
                let pe = self.chan(r.t3_phi_err, tri, pol);
                for c in 0..nw {
                    amp.push(a[c]);
                    ampe.push(ae[c]);
                    phi.push(ph[c].to_degrees());
                    phie.push(pe[c].to_degrees());
                    flag.push(
                        r.n_dit == 0 || ![a[c], ae[c], ph[c], pe[c]].iter().all(|x| x.is_finite()),
                    );
                }
                sta.extend([i, j, k].map(|x| STA_INDEX_BASE + x as i16));
            }
        }
        let mut cols = self.times(recs, N_TRI, true);
        cols.push(col("T3AMP", "", f64s(amp, nw)));
        cols.push(col("T3AMPERR", "", f64s(ampe, nw)));
        cols.push(col("T3PHI", "deg", f64s(phi, nw)));
        cols.push(col("T3PHIERR", "deg", f64s(phie, nw)));
        cols.extend(self.uv_columns(
            &["U1COORD", "V1COORD", "U2COORD", "V2COORD"],
            recs,
            &triangle_pairs(),
        ));
        cols.push(col("STA_INDEX", "", i16s(sta, 3)));
        cols.push(col(
            "FLAG",
            "",
            ColumnData::Bool {
                values: flag,
                repeat: nw,
            },
        ));
        cols.extend(self.extras(kind, recs, N_TRI));
        t.columns = cols;
        t
    }

    fn flux_table(&self, kind: Kind, recs: &[Record], pol: usize) -> Table {
        let nw = self.nwave;
        let mut t = self.common("OI_FLUX", 1);
        t.set_keyword("CALSTAT", KeyValue::Str("U".into()), "Uncalibrated fluxes");
        let (mut fl, mut fe, mut flag, mut sta) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in recs {
            for tel in 0..N_TEL {
                let a = self.chan(r.flux, tel, pol);
                let e = self.chan(&r.flux_err, tel, pol);
                for c in 0..nw {
                    fl.push(a[c]);
                    fe.push(e[c]);
                    flag.push(r.n_dit == 0 || !(a[c].is_finite() && e[c].is_finite()));
                }
                sta.push(STA_INDEX_BASE + tel as i16);
            }
        }
        // OI_FLUX has no TIME column in OIFITS v2.
        let mut cols = self.times(recs, N_TEL, false);
        cols.push(col("FLUXDATA", &self.flux_unit, f64s(fl, nw)));
        cols.push(col("FLUXERR", &self.flux_unit, f64s(fe, nw)));
        cols.push(col("STA_INDEX", "", i16s(sta, 1)));
        cols.push(col(
            "FLAG",
            "",
            ColumnData::Bool {
                values: flag,
                repeat: nw,
            },
        ));
        cols.extend(self.extras(kind, recs, N_TEL));
        t.columns = cols;
        t
    }
}

/// The baselines in canonical order, one `(STA_INDEX[0], STA_INDEX[1])` each.
fn baseline_pairs() -> Vec<Vec<(usize, usize)>> {
    BASELINES.iter().map(|&b| vec![b]).collect()
}

/// Triangle ijk: (u1, v1) = baseline ij, (u2, v2) = baseline jk, as OIFITS defines them.
fn triangle_pairs() -> Vec<Vec<(usize, usize)>> {
    TRIANGLES
        .iter()
        .map(|&(i, j, k)| vec![(i, j), (j, k)])
        .collect()
}

fn target_table(p: &OifitsProduct) -> Table {
    let s16 = |s: &str| ColumnData::Str {
        values: vec![s.to_string()],
        width: s.len().max(16),
    };
    let d = |x: f64| f64s(vec![x], 1);
    let e = |x: f32| ColumnData::F32 {
        values: vec![x],
        repeat: 1,
    };
    let mut t = Table::new("OI_TARGET");
    t.set_keyword("OI_REVN", KeyValue::Int(2), "Revision number of the table");
    t.columns = vec![
        col("TARGET_ID", "", i16s(vec![1], 1)),
        col("TARGET", "", s16(&p.target)),
        col("RAEP0", "deg", d(p.ra_dec_deg.0)),
        col("DECEP0", "deg", d(p.ra_dec_deg.1)),
        col("EQUINOX", "yr", e(2000.0)),
        col("RA_ERR", "deg", d(0.0)),
        col("DEC_ERR", "deg", d(0.0)),
        col("SYSVEL", "m/s", d(0.0)),
        col(
            "VELTYP",
            "",
            ColumnData::Str {
                values: vec!["UNKNOWN".into()],
                width: 8,
            },
        ),
        col(
            "VELDEF",
            "",
            ColumnData::Str {
                values: vec!["OPTICAL".into()],
                width: 8,
            },
        ),
        col("PMRA", "deg/yr", d(0.0)),
        col("PMDEC", "deg/yr", d(0.0)),
        col("PMRA_ERR", "deg/yr", d(0.0)),
        col("PMDEC_ERR", "deg/yr", d(0.0)),
        col("PARALLAX", "deg", e(0.0)),
        col("PARA_ERR", "deg", e(0.0)),
        col("SPECTYP", "", s16("UNKNOWN")),
    ];
    t
}

fn array_table(p: &OifitsProduct) -> Table {
    let width = p
        .stations
        .iter()
        .flat_map(|s| [s.tel_name.len(), s.sta_name.len()])
        .max()
        .unwrap_or(0)
        .max(16);
    let mut t = Table::new("OI_ARRAY");
    t.set_keyword("OI_REVN", KeyValue::Int(2), "Revision number of the table");
    t.set_keyword("ARRNAME", KeyValue::Str("VLTI".into()), "Array name");
    t.set_keyword(
        "FRAME",
        KeyValue::Str("GEOCENTRIC".into()),
        "Coordinate frame",
    );
    for (k, v) in ["ARRAYX", "ARRAYY", "ARRAYZ"].iter().zip(VLTI_ARRAY_XYZ) {
        t.set_keyword(k, KeyValue::Float(v), "[m] VLTI array centre");
    }
    let st = &p.stations;
    t.columns = vec![
        col(
            "TEL_NAME",
            "",
            ColumnData::Str {
                values: st.iter().map(|s| s.tel_name.clone()).collect(),
                width,
            },
        ),
        col(
            "STA_NAME",
            "",
            ColumnData::Str {
                values: st.iter().map(|s| s.sta_name.clone()).collect(),
                width,
            },
        ),
        col(
            "STA_INDEX",
            "",
            i16s((0..N_TEL as i16).map(|i| STA_INDEX_BASE + i).collect(), 1),
        ),
        col(
            "DIAMETER",
            "m",
            ColumnData::F32 {
                values: st.iter().map(|s| s.diameter_m as f32).collect(),
                repeat: 1,
            },
        ),
        col(
            "STAXYZ",
            "m",
            f64s(st.iter().flat_map(|s| s.staxyz_m).collect(), 3),
        ),
        // Single-mode fibre: the field is the diffraction lobe, FWHM ≈ λ/D at 2.2 µm.
        col(
            "FOV",
            "arcsec",
            f64s(
                st.iter()
                    .map(|s| (2.2e-6 / s.diameter_m).to_degrees() * 3600.0)
                    .collect(),
                1,
            ),
        ),
        col(
            "FOVTYPE",
            "",
            ColumnData::Str {
                values: vec!["FWHM".into(); N_TEL],
                width: 6,
            },
        ),
    ];
    t
}

fn wavelength_table(p: &OifitsProduct, insname: &str, extver: i64) -> Table {
    let mut t = Table::new("OI_WAVELENGTH");
    t.set_keyword("OI_REVN", KeyValue::Int(2), "Revision number of the table");
    t.set_keyword("INSNAME", KeyValue::Str(insname.into()), "Instrument name");
    t.set_keyword("EXTVER", KeyValue::Int(extver), "");
    t.set_keyword(
        "NWAVE",
        KeyValue::Int(p.wavelengths_m.len() as i64),
        "Spectral channels",
    );
    let e = |v: &[f64]| ColumnData::F32 {
        values: v.iter().map(|&x| x as f32).collect(),
        repeat: 1,
    };
    t.columns = vec![
        col("EFF_WAVE", "m", e(&p.wavelengths_m)),
        col("EFF_BAND", "m", e(&p.bandwidths_m)),
    ];
    t
}

fn primary_header(p: &OifitsProduct, date_obs: &str, mjd_end: f64, history: &[String]) -> Header {
    let s = |v: &str| KeyValue::Str(v.to_string());
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    let date = mjd_to_iso(40587.0 + now / 86400.0);
    let pol = match p.polarization {
        Polarization::Combined => "COMBINED",
        Polarization::Split => "SPLIT",
    };
    let mut h = Header {
        keywords: vec![
            kw(
                "ORIGIN",
                s("gravity-ft"),
                "Institution or software that created the file",
            ),
            kw("DATE", s(&date[..19]), "UTC date the file was written"),
            kw("DATE-OBS", s(date_obs), "UTC start of the exposure"),
            kw("CONTENT", s("OIFITS2"), "Standard: OIFITS version 2"),
            kw("TELESCOP", s("ESO-VLTI"), "Telescope"),
            kw("INSTRUME", s("GRAVITY"), "Instrument"),
            kw("OBSERVER", s("UNKNOWN"), "Observer"),
            kw("OBJECT", s(&p.target), "Target"),
            kw(
                "INSMODE",
                s(&format!("FT {pol}")),
                "Instrument mode (fringe tracker)",
            ),
            kw(
                "REFERENC",
                s("Lacour et al. 2019, A&A 624, A99"),
                "Bibliographic reference",
            ),
            kw("PROG_ID", s("UNKNOWN"), "Programme"),
            kw(
                "PROCSOFT",
                s(concat!("gravity-ft ", env!("CARGO_PKG_VERSION"))),
                "Software",
            ),
            kw("OBSTECH", s("FRINGE_TRACKING"), "Observing technique"),
            kw(
                "MJD-OBS",
                KeyValue::Float(p.mjd_start),
                "MJD of the acquisition start",
            ),
            kw(
                "MJD-END",
                KeyValue::Float(mjd_end),
                "MJD of the end of the last frame",
            ),
            kw(
                "RA",
                KeyValue::Float(p.ra_dec_deg.0),
                "[deg] Target right ascension",
            ),
            kw(
                "DEC",
                KeyValue::Float(p.ra_dec_deg.1),
                "[deg] Target declination",
            ),
            kw("EQUINOX", KeyValue::Float(2000.0), "Equinox of RA, DEC"),
            kw(
                "NUM_CHAN",
                KeyValue::Int(p.wavelengths_m.len() as i64),
                "Spectral channels",
            ),
        ],
    };
    for k in &p.extra_keywords {
        h.set(&k.name, k.value.clone(), &k.comment);
    }
    if let Some(KeyValue::Str(prog)) = p
        .extra_keywords
        .iter()
        .find(|k| k.name == "ESO OBS PROG ID")
        .map(|k| &k.value)
    {
        h.set("PROG_ID", KeyValue::Str(prog.clone()), "Programme");
    }
    for n in history {
        h.keywords.push(kw("HISTORY", s(n), ""));
    }
    h
}

/// `YYYY-MM-DDThh:mm:ss.sss` (UTC) of a modified Julian date, rounded to the millisecond.
pub fn mjd_to_iso(mjd: f64) -> String {
    crate::io::UtcTime::from_mjd(mjd).round_ms().iso_ms()
}

/// MJD of an ISO-8601 UTC date `YYYY-MM-DD[Thh:mm:ss[.fff…]]` (the form of `DATE-OBS` and
/// `ESO PCR ACQ START`); `None` for anything else.
pub fn iso_to_mjd(iso: &str) -> Option<f64> {
    crate::io::UtcTime::parse_iso(iso).map(crate::io::UtcTime::mjd)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iso_dates_to_mjd_and_back() {
        assert_eq!(iso_to_mjd("1858-11-17T00:00:00"), Some(0.0));
        assert_eq!(iso_to_mjd("1970-01-01"), Some(40587.0));
        assert_eq!(iso_to_mjd("2000-01-01T12:00:00.000"), Some(51544.5));
        assert_eq!(iso_to_mjd("2000-03-01T00:00:00"), Some(51604.0));
        // The ESO product's DATE-OBS 2016-01-09T10:48:25 ↔ MJD-OBS 57396.45029487 (to 1 ms).
        let m = iso_to_mjd("2016-01-09T10:48:25.4768").unwrap();
        assert!((m - 57396.45029487).abs() * 86400.0 < 1e-3, "{m}");
        for mjd in [0.0, 40587.25, 51544.5, 60658.0, 61388.999] {
            let back = iso_to_mjd(&mjd_to_iso(mjd)).unwrap();
            assert!((back - mjd).abs() * 86400.0 < 1e-3, "{mjd} -> {back}");
        }
        for bad in [
            "",
            "2026-13-01",
            "2026-12-15T25:00:00",
            "yesterday",
            "2026-12",
        ] {
            assert_eq!(iso_to_mjd(bad), None, "{bad}");
        }
    }

    #[test]
    fn mjd_dates() {
        assert_eq!(mjd_to_iso(0.0), "1858-11-17T00:00:00.000");
        assert_eq!(mjd_to_iso(40587.0), "1970-01-01T00:00:00.000");
        assert_eq!(mjd_to_iso(51544.5), "2000-01-01T12:00:00.000");
        // The ESO product: MJD-OBS = 57396.45029487 ↔ DATE-OBS 2016-01-09T10:48:25.
        assert_eq!(&mjd_to_iso(57396.45029487)[..19], "2016-01-09T10:48:25");
    }
}
