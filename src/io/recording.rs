//! The container-independent model of one exposure (DESIGN.md §7).
//!
//! An exposure is a primary header (ESO keywords), a detector layout (`IMAGING_DETECTOR_FT`,
//! `OI_WAVELENGTH`, `nx`), a stream of frames (`IMAGING_DATA_FT`: `TIME` + `PIX`) and optionally
//! the real-time controller's table (`OPDC`). The FITS reader/writer and the MCAP night log both
//! map to these types, so every subcommand reads exposures the same way whatever the container:
//! frames are streamed in blocks through [`Recording::read_frames`], never loaded whole.

use crate::geometry::{parse_regname, RegionName};
use crate::instrument::{Polarization, N_OUT};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::PathBuf;

/// An error reading or writing a recording, naming the file and the place in it.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    /// The file cannot be opened, read or written.
    #[error("{file}: {message}")]
    File {
        /// The file.
        file: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The file is readable but its content is not what the layout requires.
    #[error("{file}: {extension}{}: {message}", column.as_ref().map(|c| format!(", column {c}")).unwrap_or_default())]
    Content {
        /// The file.
        file: PathBuf,
        /// Extension (HDU name, or MCAP channel).
        extension: String,
        /// Column, when one is at fault.
        column: Option<String>,
        /// What is wrong.
        message: String,
    },
}

impl IoError {
    /// A content error in `extension` (and `column`).
    pub fn content(
        file: impl Into<PathBuf>,
        extension: impl Into<String>,
        column: Option<&str>,
        message: impl Into<String>,
    ) -> IoError {
        IoError::Content {
            file: file.into(),
            extension: extension.into(),
            column: column.map(str::to_string),
            message: message.into(),
        }
    }
}

/// `ESO DPR TYPE` of an exposure (DESIGN.md §10).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum DprType {
    /// Detector dark.
    Dark,
    /// Sky background.
    Sky,
    /// One-beam flat (one shutter open).
    Flat,
    /// Two-beam P2VM scan.
    P2vm,
    /// Four-beam wavelength calibration.
    Wave,
    /// Piezo top-hat injection.
    Piezotf,
    /// Delay-line top-hat injection.
    Vltitf,
    /// Science or calibrator observation.
    Object,
}

impl DprType {
    /// All types, in the order of DESIGN.md §10.
    pub const ALL: [DprType; 8] = [
        DprType::Dark,
        DprType::Sky,
        DprType::Flat,
        DprType::P2vm,
        DprType::Wave,
        DprType::Piezotf,
        DprType::Vltitf,
        DprType::Object,
    ];

    /// The keyword value.
    pub fn as_str(self) -> &'static str {
        match self {
            DprType::Dark => "DARK",
            DprType::Sky => "SKY",
            DprType::Flat => "FLAT",
            DprType::P2vm => "P2VM",
            DprType::Wave => "WAVE",
            DprType::Piezotf => "PIEZOTF",
            DprType::Vltitf => "VLTITF",
            DprType::Object => "OBJECT",
        }
    }

    /// Parse a keyword value. ESO files may carry compound values such as `WAVE,LAMP` or
    /// `OBJECT,SINGLE`: the first word decides.
    pub fn parse(s: &str) -> Option<DprType> {
        let first = s
            .trim()
            .split([',', ' '])
            .next()
            .unwrap_or("")
            .to_ascii_uppercase();
        DprType::ALL.into_iter().find(|t| t.as_str() == first)
    }
}

impl fmt::Display for DprType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The value of a header keyword.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum KeyValue {
    /// Logical.
    Bool(bool),
    /// Integer.
    Int(i64),
    /// Real.
    Float(f64),
    /// Character string.
    Str(String),
}

/// One primary-header keyword. `name` is the ESO hierarchical name without `HIERARCH`
/// (`ESO DPR TYPE`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Keyword {
    /// Keyword name.
    pub name: String,
    /// Value.
    pub value: KeyValue,
    /// Comment (may be empty).
    pub comment: String,
}

/// The value of keyword `name` in a list (primary header or extension).
pub fn find_keyword<'a>(keywords: &'a [Keyword], name: &str) -> Option<&'a KeyValue> {
    keywords.iter().find(|k| k.name == name).map(|k| &k.value)
}

/// Replace keyword `name` in a list, or append it.
pub fn set_keyword(keywords: &mut Vec<Keyword>, name: &str, value: KeyValue, comment: &str) {
    if let Some(k) = keywords.iter_mut().find(|k| k.name == name) {
        k.value = value;
        k.comment = comment.to_string();
    } else {
        keywords.push(Keyword {
            name: name.into(),
            value,
            comment: comment.into(),
        });
    }
}

/// The primary header of an exposure, in order, with typed accessors for what the tool uses.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Keywords in file order.
    pub keywords: Vec<Keyword>,
}

impl Header {
    /// The keyword `name`, if present.
    pub fn get(&self, name: &str) -> Option<&KeyValue> {
        find_keyword(&self.keywords, name)
    }

    /// Set (replace or append) a keyword.
    pub fn set(&mut self, name: &str, value: KeyValue, comment: &str) {
        set_keyword(&mut self.keywords, name, value, comment);
    }

    /// A string keyword.
    pub fn string(&self, name: &str) -> Option<&str> {
        match self.get(name)? {
            KeyValue::Str(s) => Some(s.as_str()),
            _ => None,
        }
    }

    /// A numeric keyword (integers convert).
    pub fn float(&self, name: &str) -> Option<f64> {
        match self.get(name)? {
            KeyValue::Float(x) => Some(*x),
            KeyValue::Int(i) => Some(*i as f64),
            KeyValue::Str(s) => s.trim().parse().ok(),
            KeyValue::Bool(_) => None,
        }
    }

    /// An integer keyword.
    pub fn int(&self, name: &str) -> Option<i64> {
        match self.get(name)? {
            KeyValue::Int(i) => Some(*i),
            KeyValue::Float(x) if x.fract() == 0.0 => Some(*x as i64),
            KeyValue::Str(s) => s.trim().parse().ok(),
            _ => None,
        }
    }

    /// A logical keyword (`T`/`F`, or the strings `T`, `F`, `OPEN`, `CLOSED`).
    pub fn bool(&self, name: &str) -> Option<bool> {
        match self.get(name)? {
            KeyValue::Bool(b) => Some(*b),
            KeyValue::Str(s) => match s.trim().to_ascii_uppercase().as_str() {
                "T" | "TRUE" | "OPEN" => Some(true),
                "F" | "FALSE" | "CLOSED" | "CLOSE" => Some(false),
                _ => None,
            },
            KeyValue::Int(i) => Some(*i != 0),
            KeyValue::Float(_) => None,
        }
    }

    /// Reject a `ESO DPR TYPE` that is present but not one of [`DprType::ALL`]: a recording of an
    /// unknown kind would be processed as something it is not. A missing keyword is accepted
    /// (pipeline products such as dark maps have `ESO PRO CATG` instead).
    pub fn check_dpr_type(&self) -> Result<(), String> {
        match self.get("ESO DPR TYPE") {
            None => Ok(()),
            Some(KeyValue::Str(s)) if DprType::parse(s).is_some() => Ok(()),
            Some(v) => Err(format!(
                "keyword ESO DPR TYPE: unknown value {v:?} (known: {})",
                DprType::ALL.map(|t| t.as_str()).join(", ")
            )),
        }
    }

    /// `ESO DPR TYPE`.
    pub fn dpr_type(&self) -> Option<DprType> {
        self.string("ESO DPR TYPE").and_then(DprType::parse)
    }

    /// `ESO FT POLA MODE` (COMBINED unless SPLIT).
    pub fn polarization(&self) -> Polarization {
        match self
            .string("ESO FT POLA MODE")
            .map(|s| s.trim().to_ascii_uppercase())
        {
            Some(s) if s == "SPLIT" => Polarization::Split,
            _ => Polarization::Combined,
        }
    }

    /// Beam shutters `ESO INS SHUT11..14 ST`, beam 1..4 (None when absent).
    pub fn shutters(&self) -> [Option<bool>; 4] {
        std::array::from_fn(|t| self.bool(&format!("ESO INS SHUT1{} ST", t + 1)))
    }

    /// `ESO FT RATE`: the frame period (s).
    pub fn ft_period_s(&self) -> Option<f64> {
        self.float("ESO FT RATE")
    }

    /// `ESO DET3 SEQ1 DIT`: the FT detector integration time (s).
    pub fn ft_dit_s(&self) -> Option<f64> {
        self.float("ESO DET3 SEQ1 DIT")
    }

    /// `ESO INS DET3 GAIN` (ADU per e⁻, used as the ESO pipeline uses it: e⁻ = ADU / gain).
    pub fn gain(&self) -> Option<f64> {
        self.float("ESO INS DET3 GAIN")
    }

    /// `ESO DET2 SEQ1 DIT`: the science DIT (s), which the modulation follows.
    pub fn science_dit_s(&self) -> Option<f64> {
        self.float("ESO DET2 SEQ1 DIT")
    }

    /// `ESO FT KAL P{t}_RESP{k}`: the piezo taps in the header, when all 20 are present.
    pub fn piezo_taps(&self) -> Option<[[f64; 5]; 4]> {
        let mut taps = [[0.0; 5]; 4];
        for (t, row) in taps.iter_mut().enumerate() {
            for (k, a) in row.iter_mut().enumerate() {
                *a = self.float(&format!("ESO FT KAL P{}_RESP{}", t + 1, k + 1))?;
            }
        }
        Some(taps)
    }
}

/// One row of `IMAGING_DETECTOR_FT`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorRegion {
    /// `REGION` (1-based).
    pub region: i32,
    /// `DETECTOR`.
    pub detector: i32,
    /// `PORTS` (the two beams, 1-based, in the region's order).
    pub ports: [i32; 2],
    /// `CORRELATION`.
    pub correlation: i32,
    /// `REGNAME`, e.g. `34-A-C`.
    pub regname: String,
    /// `CENTER` (pixel coordinates, informative).
    pub center: [f64; 2],
}

/// Detector layout of an exposure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Layout {
    /// Rows of `IMAGING_DETECTOR_FT` (24, or 48 interleaved in split polarization).
    pub regions: Vec<DetectorRegion>,
    /// `OI_WAVELENGTH` `EFF_WAVE` (m).
    pub wavelengths_m: Vec<f64>,
    /// `OI_WAVELENGTH` `EFF_BAND` (m).
    pub bandwidths_m: Vec<f64>,
    /// Pixels per output.
    pub nx: usize,
    /// Polarization mode.
    pub polarization: Polarization,
}

impl Layout {
    /// Image width (`24·nx`).
    pub fn sizex(&self) -> usize {
        N_OUT * self.nx
    }

    /// Image height (`nwave·npol`).
    pub fn sizey(&self) -> usize {
        self.wavelengths_m.len() * self.polarization.count()
    }

    /// Pixels per frame.
    pub fn npix(&self) -> usize {
        self.sizex() * self.sizey()
    }

    /// The 24 outputs of one polarization, parsed from `REGNAME` (in split polarization the
    /// rows are interleaved: row `2r` is output `r` of the first polarization).
    pub fn outputs(&self) -> Result<Vec<RegionName>, String> {
        let npol = self.polarization.count();
        if self.regions.len() != N_OUT * npol {
            return Err(format!(
                "{} rows, expected {} for {:?} polarization",
                self.regions.len(),
                N_OUT * npol,
                self.polarization
            ));
        }
        self.regions
            .iter()
            .step_by(npol)
            .map(|r| parse_regname(&r.regname))
            .collect()
    }

    /// Check the layout against itself (region count, names, wavelengths).
    pub fn validate(&self) -> Result<(), String> {
        self.outputs()?;
        if self.wavelengths_m.len() < 2 {
            return Err(format!(
                "{} spectral channels (at least 2)",
                self.wavelengths_m.len()
            ));
        }
        if self.bandwidths_m.len() != self.wavelengths_m.len() {
            return Err("EFF_BAND and EFF_WAVE have different lengths".into());
        }
        if self
            .wavelengths_m
            .iter()
            .any(|w| !(w.is_finite() && *w > 0.0 && *w < 1e-4))
        {
            return Err("EFF_WAVE values are not wavelengths in metres".into());
        }
        if !(self.nx == 1 || self.nx == 2) {
            return Err(format!("{} pixels per output (1 or 2)", self.nx));
        }
        Ok(())
    }
}

/// A block of frames: `time_us[i]` and `pix[i·npix .. (i+1)·npix]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameBlock {
    /// `TIME` of each frame (µs since `ESO PCR ACQ START`).
    pub time_us: Vec<i64>,
    /// Pixels (ADU), frame after frame.
    pub pix: Vec<f32>,
}

impl FrameBlock {
    /// Number of frames in the block.
    pub fn len(&self) -> usize {
        self.time_us.len()
    }

    /// True when the block holds no frame.
    pub fn is_empty(&self) -> bool {
        self.time_us.is_empty()
    }

    /// Pixels of frame `i` of the block.
    pub fn frame(&self, i: usize, npix: usize) -> &[f32] {
        &self.pix[i * npix..(i + 1) * npix]
    }

    /// Forget the frames, keep the buffers.
    pub fn clear(&mut self) {
        self.time_us.clear();
        self.pix.clear();
    }
}

/// The `OPDC` table, struct of arrays. Required: `TIME`. Every other column is optional (a
/// reader tolerates missing columns and reports which were present).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Opdc {
    /// `TIME` (µs).
    pub time_us: Vec<i64>,
    /// `STATE` (0 IDLE, 1 SEARCHING, 2 TRACKING for files written by `simulate`).
    pub state: Option<Vec<i32>>,
    /// `OPD` (6 per row, rad).
    pub opd: Option<Vec<[f32; 6]>>,
    /// `PIEZO_DL_OFFSET` (4 per row, V).
    pub piezo_dl_offset: Option<Vec<[f32; 4]>>,
    /// `VLTI_DL_OFFSET` (4 per row, m).
    pub vlti_dl_offset: Option<Vec<[f32; 4]>>,
    /// `KALMAN_OPD` (6 per row, rad).
    pub kalman_opd: Option<Vec<[f32; 6]>>,
    /// `KALMAN_PIEZO` (4 per row, rad).
    pub kalman_piezo: Option<Vec<[f32; 4]>>,
    /// `STEPS` (modulation bit field).
    pub steps: Option<Vec<i32>>,
    /// `BASELINE_STATE` (bit field).
    pub baseline_state: Option<Vec<i32>>,
    /// Double-precision piezo commands (rad per beam) written by `simulate` for exact replay
    /// tests (`SIM_U_PIEZO`, 4D).
    pub sim_u_piezo: Option<Vec<[f64; 4]>>,
    /// Double-precision delay-line offsets (m) written by `simulate` (`SIM_DL`, 4D).
    pub sim_dl: Option<Vec<[f64; 4]>>,
}

impl Opdc {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.time_us.len()
    }

    /// True when the table has no row.
    pub fn is_empty(&self) -> bool {
        self.time_us.is_empty()
    }

    /// Names of the optional columns present.
    pub fn columns_present(&self) -> Vec<&'static str> {
        let mut c = vec!["TIME"];
        let opt: [(&'static str, bool); 10] = [
            ("STATE", self.state.is_some()),
            ("OPD", self.opd.is_some()),
            ("PIEZO_DL_OFFSET", self.piezo_dl_offset.is_some()),
            ("VLTI_DL_OFFSET", self.vlti_dl_offset.is_some()),
            ("KALMAN_OPD", self.kalman_opd.is_some()),
            ("KALMAN_PIEZO", self.kalman_piezo.is_some()),
            ("STEPS", self.steps.is_some()),
            ("BASELINE_STATE", self.baseline_state.is_some()),
            ("SIM_U_PIEZO", self.sim_u_piezo.is_some()),
            ("SIM_DL", self.sim_dl.is_some()),
        ];
        c.extend(opt.iter().filter(|(_, p)| *p).map(|(n, _)| *n));
        c
    }
}

/// Encode the modulation of four beams into `STEPS`: 4 bits per telescope in π/8 units, values
/// mod 2π; beam 4 is written at both bit 12–15 (a community script) and 16–19 (the ESO
/// pipeline).
pub fn encode_steps(u_mod: &[f64; 4]) -> i32 {
    let code = |x: f64| -> i32 {
        let eighths = (x / (std::f64::consts::PI / 8.0)).round() as i64;
        eighths.rem_euclid(16) as i32
    };
    let mut v = 0i32;
    for t in 0..3 {
        v |= code(u_mod[t]) << (4 * t);
    }
    let b4 = code(u_mod[3]);
    v | (b4 << 12) | (b4 << 16)
}

/// Decode `STEPS` into the modulation phase of four beams (rad in [0, 2π)), reading beam 4 at
/// bits 16–19 first and at 12–15 when those are zero.
pub fn decode_steps(v: i32) -> [f64; 4] {
    let unit = std::f64::consts::PI / 8.0;
    let field = |shift: u32| ((v >> shift) & 0xF) as f64 * unit;
    let b4_hi = (v >> 16) & 0xF;
    let b4 = if b4_hi != 0 { field(16) } else { field(12) };
    [field(0), field(4), field(8), b4]
}

/// Gaps in a `TIME` series: steps longer than 1.5× the median step (DESIGN.md §7).
/// Returns (index of the frame after the gap, gap length in µs).
pub fn time_gaps(time_us: &[i64]) -> Vec<(usize, i64)> {
    if time_us.len() < 3 {
        return vec![];
    }
    let mut steps: Vec<i64> = time_us.windows(2).map(|w| w[1] - w[0]).collect();
    let mut sorted = steps.clone();
    sorted.sort_unstable();
    let median = sorted[sorted.len() / 2];
    steps
        .drain(..)
        .enumerate()
        .filter(|(_, s)| (*s as f64) > 1.5 * median as f64)
        .map(|(i, s)| (i + 1, s))
        .collect()
}

/// Unwrap a 32-bit `TIME` that wrapped (1J µs wraps after 35.8 min): a step backwards by more
/// than half the range is a wrap.
pub fn unwrap_time_1j(raw: &[i32]) -> Vec<i64> {
    let mut u = TimeUnwrap::default();
    raw.iter().map(|&r| u.push(r as i64).0).collect()
}

/// The rule of [`unwrap_time_1j`], one value at a time, for readers that unwrap block by block.
#[derive(Debug, Clone, Copy, Default)]
pub struct TimeUnwrap {
    prev: Option<i64>,
    offset: i64,
}

impl TimeUnwrap {
    /// The next stored value → (unwrapped time, whether 2³² was added from this value on).
    pub fn push(&mut self, raw: i64) -> (i64, bool) {
        let mut t = raw + self.offset;
        let mut wrapped = false;
        if let Some(p) = self.prev {
            if p - t > (1i64 << 31) {
                self.offset += 1i64 << 32;
                t += 1i64 << 32;
                wrapped = true;
            }
        }
        self.prev = Some(t);
        (t, wrapped)
    }
}

/// A readable exposure, whatever its container. Frames are read in blocks so that memory does
/// not grow with the exposure.
pub trait Recording: Send {
    /// Where it comes from (file, or file#exposure for a night log).
    fn source(&self) -> String;
    /// Primary header.
    fn header(&self) -> &Header;
    /// Detector layout.
    fn layout(&self) -> &Layout;
    /// Number of frames.
    fn n_frames(&self) -> usize;
    /// A night log's acquisition start of the exposure (ns since the Unix epoch), which names
    /// it when its header has no date ([`crate::io::ExposureIdentity`]); None for a FITS file,
    /// whose header is all there is.
    fn acquisition_start_ns(&self) -> Option<u64> {
        None
    }
    /// The largest value the pixels' storage can hold, when they are stored as integers (a
    /// pixel there was clipped by the format: saturated). `None` for floating-point pixels.
    fn pixel_ceiling(&self) -> Option<f64> {
        None
    }
    /// Read up to `max` frames starting at frame `start` into `block` (cleared first); returns
    /// the number read (0 at the end).
    fn read_frames(
        &mut self,
        start: usize,
        max: usize,
        block: &mut FrameBlock,
    ) -> Result<usize, IoError>;
    /// All frame times (µs) without the pixels.
    fn frame_times(&mut self) -> Result<Vec<i64>, IoError>;
    /// Number of rows of the OPDC table (0 when the exposure has none).
    fn opdc_len(&mut self) -> Result<usize, IoError>;
    /// Rows `start .. start + max` of the OPDC table (fewer at its end; `None` when the exposure
    /// has no OPDC). A replay reads the table in such blocks, so that its memory does not grow
    /// with the exposure.
    fn read_opdc(&mut self, start: usize, max: usize) -> Result<Option<Opdc>, IoError>;
    /// The whole OPDC table, if the exposure has one.
    fn opdc(&mut self) -> Result<Option<Opdc>, IoError> {
        let n = self.opdc_len()?;
        self.read_opdc(0, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_round_trip_with_both_beam4_positions() {
        let pi2 = std::f64::consts::FRAC_PI_2;
        let u = [pi2, -pi2, pi2, -pi2];
        let v = encode_steps(&u);
        assert_eq!((v >> 12) & 0xF, (v >> 16) & 0xF);
        let d = decode_steps(v);
        for t in 0..4 {
            let expect = u[t].rem_euclid(2.0 * std::f64::consts::PI);
            assert!(
                (d[t] - expect).abs() < 1e-12,
                "beam {t}: {} vs {expect}",
                d[t]
            );
        }
        // A file with beam 4 only at 12–15 (community script) still decodes.
        assert!((decode_steps(12 << 12)[3] - 1.5 * std::f64::consts::PI).abs() < 1e-12);
    }

    #[test]
    fn gaps_and_wraps() {
        let t: Vec<i64> = (0..100)
            .map(|k| k * 1100)
            .chain((103..110).map(|k| k * 1100))
            .collect();
        assert_eq!(time_gaps(&t), vec![(100, 4 * 1100)]);
        let raw = [i32::MAX - 1000, i32::MAX - 10, i32::MIN + 90];
        let u = unwrap_time_1j(&raw);
        assert_eq!(u[2] - u[1], 101);
    }

    #[test]
    fn dpr_types_and_shutters() {
        assert_eq!(DprType::parse("WAVE,LAMP"), Some(DprType::Wave));
        assert_eq!(DprType::parse("piezotf"), Some(DprType::Piezotf));
        assert_eq!(DprType::parse("BIAS"), None);
        let mut h = Header::default();
        h.set("ESO INS SHUT11 ST", KeyValue::Bool(true), "");
        h.set("ESO INS SHUT12 ST", KeyValue::Str("F".into()), "");
        assert_eq!(h.shutters(), [Some(true), Some(false), None, None]);
    }
}
