//! Provenance of the FITS products (DESIGN.md §11 "Products"): what made a file, from what, and
//! when, in its primary header, so that a product found alone says where it came from.
//!
//! [`Provenance::apply`] writes, on every product (`p2vm.fits`, `piezo.fits`, `ar.fits`,
//! `vis.oifits`):
//!
//! - `DATE` (UTC, when the file was written), `ESO PRO CATG` (the caller's), `ESO PRO TYPE =
//!   'REDUCED'`;
//! - `ESO PRO REC1 ID` (the subcommand: `calibrate`, `identify-piezo`, `fit-atmosphere`,
//!   `replay`), `ESO PRO REC1 DRS ID` and `PIPE ID = 'gravity-ft/<version>'`, `GRAVITY-FT
//!   VERSION`;
//! - `GRAVITY-FT CMDLINE`: the command line, shell-quoted (a long string continued on `CONTINUE`
//!   cards, which `io::fits` writes and reads);
//! - per input, `ESO PRO REC1 RAWn NAME` (raw exposures) or `ESO PRO REC1 CALn NAME`
//!   (calibrations) with the file's name without its folder, as ESO writes it; `RAWn CATG` /
//!   `CALn CATG` for every input (ESO's raw tags, [`raw_catg`], our products' categories, and
//!   [`DARK_CATG`]… for the rest: PMOIRED reads them all, with `PIPE ID`);
//!   `GRAVITY-FT RAWn EXPOSURE` / `CALn EXPOSURE` for an exposure of a night log (0-based, as
//!   `--exposure`); `GRAVITY-FT RAWn BLAKE3` / `CALn BLAKE3`: the BLAKE3 of the file (about
//!   5 GB/s, each file read once however many of its exposures are inputs).
//!
//! - per recipe parameter, `ESO PRO REC1 PARAMn NAME` (the option's name as the command line
//!   spells it, without `--`) and `ESO PRO REC1 PARAMn VALUE` (its value in effect, defaults
//!   included, as a string), as ESO's recipes record theirs.
//!
//! Names without a folder keep a product independent of where its inputs were when it was
//! made: a batch and the standalone subcommands on the same files write the same cards but the
//! command line and `DATE`, the only cards that differ from one run to the next.

use super::error::{Context, Result};
use crate::io::{Header, KeyValue};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `ESO PRO REC1 DRS ID`: the software and its version.
pub const DRS_ID: &str = concat!("gravity-ft/", env!("CARGO_PKG_VERSION"));

/// The keyword holding the command line.
pub const CMDLINE_KEY: &str = "GRAVITY-FT CMDLINE";

/// One input of a product.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProvenanceInput {
    /// The file.
    pub path: PathBuf,
    /// The exposure of a night log.
    pub exposure: Option<usize>,
    /// Its category (`P2VM_RAW`, `PIEZO_FIT`, ...), when known.
    pub catg: String,
}

/// What a product was made by and from.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Provenance {
    /// The recipe: the subcommand that made the product.
    pub recipe: String,
    /// The command line (`std::env::args()`, or a batch's with its unit).
    pub command_line: Vec<String>,
    /// Raw exposures (`RAWn`).
    pub raw: Vec<ProvenanceInput>,
    /// Calibrations (`CALn`).
    pub cal: Vec<ProvenanceInput>,
    /// Recipe parameters in effect (`PARAMn NAME`, `PARAMn VALUE`), in the recipe's order.
    pub params: Vec<(String, String)>,
}

impl Provenance {
    /// A product of `recipe` run as `command_line`, inputs to be added.
    pub fn new(recipe: &str, command_line: &[String]) -> Provenance {
        Provenance {
            recipe: recipe.to_string(),
            command_line: command_line.to_vec(),
            raw: vec![],
            cal: vec![],
            params: vec![],
        }
    }

    /// Add a recipe parameter in effect (`name` without `--`; the value as a user would type
    /// it).
    pub fn with_param(mut self, name: &str, value: impl std::fmt::Display) -> Self {
        self.params.push((name.to_string(), value.to_string()));
        self
    }

    /// Add a raw exposure.
    pub fn with_raw(mut self, path: &Path, exposure: Option<usize>, catg: &str) -> Self {
        self.raw.push(ProvenanceInput {
            path: path.to_path_buf(),
            exposure,
            catg: catg.to_string(),
        });
        self
    }

    /// Add a calibration.
    pub fn with_cal(mut self, path: &Path, catg: &str) -> Self {
        self.cal.push(ProvenanceInput {
            path: path.to_path_buf(),
            exposure: None,
            catg: catg.to_string(),
        });
        self
    }

    /// Set the provenance keywords of a product of category `catg` on `header` (module
    /// documentation). Reads every input once for its checksum.
    pub fn apply(&self, header: &mut Header, catg: &str) -> Result<()> {
        self.apply_with_digests(header, catg, &BTreeMap::new())
    }

    /// [`Provenance::apply`] with the BLAKE3 digests (hex) of some inputs known already (a
    /// replay computes them for `summary.json` while it runs): only the others are read.
    pub fn apply_with_digests(
        &self,
        header: &mut Header,
        catg: &str,
        known: &BTreeMap<PathBuf, String>,
    ) -> Result<()> {
        let s = |x: &str| KeyValue::Str(x.to_string());
        header.set("DATE", s(&utc_now_iso()), "UTC date the file was written");
        header.set("ESO PRO CATG", s(catg), "Category of the product");
        header.set("ESO PRO TYPE", s("REDUCED"), "Product type");
        header.set("ESO PRO REC1 ID", s(&self.recipe), "gravity-ft subcommand");
        header.set("ESO PRO REC1 DRS ID", s(DRS_ID), "Software and version");
        header.set(
            "ESO PRO REC1 PIPE ID",
            s(DRS_ID),
            "Pipeline (unique) identifier",
        );
        header.set(
            "GRAVITY-FT VERSION",
            s(env!("CARGO_PKG_VERSION")),
            "gravity-ft version",
        );
        header.set(
            CMDLINE_KEY,
            s(&command_line_text(&self.command_line)),
            "command line",
        );
        for (n, (name, value)) in self.params.iter().enumerate() {
            let n = n + 1;
            header.set(
                &format!("ESO PRO REC1 PARAM{n} NAME"),
                s(name),
                "Recipe parameter",
            );
            header.set(
                &format!("ESO PRO REC1 PARAM{n} VALUE"),
                s(value),
                "Value in effect",
            );
        }
        let mut digests = known.clone();
        for (kind, inputs) in [("RAW", &self.raw), ("CAL", &self.cal)] {
            for (n, input) in inputs.iter().enumerate() {
                let n = n + 1;
                let name = input.path.file_name().map_or_else(
                    || input.path.display().to_string(),
                    |f| f.to_string_lossy().into_owned(),
                );
                header.set(
                    &format!("ESO PRO REC1 {kind}{n} NAME"),
                    s(&name),
                    "File name of the input",
                );
                header.set(
                    &format!("ESO PRO REC1 {kind}{n} CATG"),
                    s(&input.catg),
                    "Category of the input",
                );
                if let Some(k) = input.exposure {
                    header.set(
                        &format!("GRAVITY-FT {kind}{n} EXPOSURE"),
                        KeyValue::Int(k as i64),
                        "exposure of the night log (0-based)",
                    );
                }
                let digest = match digests.get(&input.path) {
                    Some(d) => d.clone(),
                    None => {
                        let d = blake3_of(&input.path)?;
                        digests.insert(input.path.clone(), d.clone());
                        d
                    }
                };
                header.set(
                    &format!("GRAVITY-FT {kind}{n} BLAKE3"),
                    s(&digest),
                    "BLAKE3 of the input file",
                );
            }
        }
        Ok(())
    }
}

/// The provenance of a P2VM product of `calibrate` (which has no library job: the CLI and the
/// batch call [`crate::calib::calibrate_recordings`] themselves): its exposures as `RAWn` with
/// ESO's tags (`DARK_RAW`, `FLAT_RAW`, `P2VM_RAW`, `WAVE_RAW`), sorted by file name and
/// exposure, so that the order the files were given in, on which the product does not depend,
/// does not change its header either.
pub fn calibration_provenance(
    command_line: &[String],
    inputs: &[(crate::io::ExposureSource, crate::calib::Role)],
    opts: &crate::calib::CalibOptions,
) -> Provenance {
    use crate::calib::Role;
    let mut sorted: Vec<_> = inputs.iter().collect();
    sorted.sort_by(|a, b| {
        (a.0.path.file_name(), a.0.exposure, &a.0.path).cmp(&(
            b.0.path.file_name(),
            b.0.exposure,
            &b.0.path,
        ))
    });
    let mut p = Provenance::new("calibrate", command_line)
        .with_param("gain", gain_param(opts.gain))
        .with_param("lambda0-um", opts.lambda0_um);
    for (src, role) in sorted {
        let catg = match role {
            Role::Dark => "DARK_RAW",
            Role::Flat(_) => "FLAT_RAW",
            Role::Pair(..) => "P2VM_RAW",
            Role::Wave => "WAVE_RAW",
        };
        p = p.with_raw(&src.path, src.exposure, catg);
    }
    p
}

/// ESO's tag of a raw exposure, from its `ESO DPR TYPE` and `ESO DPR CATG`, as the GRAVITY
/// pipeline's recipes take them: an observation `SINGLE_SCI_VIS`, `SINGLE_CAL_VIS` (DPR CATG
/// CALIB) or `DUAL_…` (DPR TYPE `OBJECT,DUAL`), a sky `SINGLE_SKY_RAW` or `DUAL_SKY_RAW`, the
/// calibrations `DARK_RAW`, `FLAT_RAW`, `P2VM_RAW`, `WAVE_RAW`, `PIEZOTF_RAW`, `VLTITF_RAW`;
/// `RAW` when the header has no DPR TYPE this reads.
pub fn raw_catg(header: &Header) -> String {
    use crate::io::DprType;
    let mode = match header.string("ESO DPR TYPE") {
        Some(t) if t.to_ascii_uppercase().contains("DUAL") => "DUAL",
        _ => "SINGLE",
    };
    let calib = header
        .string("ESO DPR CATG")
        .is_some_and(|c| c.trim().eq_ignore_ascii_case("CALIB"));
    match header.dpr_type() {
        Some(DprType::Object) if calib => format!("{mode}_CAL_VIS"),
        Some(DprType::Object) => format!("{mode}_SCI_VIS"),
        Some(DprType::Sky) => format!("{mode}_SKY_RAW"),
        Some(t) => format!("{}_RAW", t.as_str()),
        None => "RAW".into(),
    }
}

/// Categories of inputs that are not ESO's: a dark given to a replay (a raw DARK or a dark
/// map), the truth file of `--initial-state`, a `--config` file, a table fit-atmosphere reads.
pub const DARK_CATG: &str = "DARK";
/// See [`DARK_CATG`].
pub const TRUTH_CATG: &str = "GRAVITY_FT_TRUTH";
/// See [`DARK_CATG`].
pub const CONFIG_CATG: &str = "GRAVITY_FT_CONFIG";
/// See [`DARK_CATG`].
pub const TABLE_CATG: &str = "GRAVITY_FT_POL_TABLE";

/// A `--gain` parameter's value: the number given, else `header` (`ESO INS DET3 GAIN`).
pub fn gain_param(gain: Option<f64>) -> String {
    gain.map_or_else(|| "header".to_string(), |g| g.to_string())
}

fn blake3_of(path: &Path) -> Result<String> {
    let mut h = blake3::Hasher::new();
    crate::io::for_each_piece(path, &mut |piece| {
        h.update(piece);
    })
    .with_context(|| format!("reading {} for its checksum", path.display()))?;
    Ok(h.finalize().to_hex().to_string())
}

/// The UTC time now, `YYYY-MM-DDThh:mm:ss` (the form of `DATE`).
pub fn utc_now_iso() -> String {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    let iso = crate::io::UtcTime::from_mjd(40587.0 + now / 86400.0).iso_ms();
    iso[..19].to_string()
}

/// The command line as a shell would take it back: words with spaces, quotes or other shell
/// characters in single quotes.
pub fn command_line_text(args: &[String]) -> String {
    args.iter()
        .map(|a| {
            let plain = !a.is_empty()
                && a.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c));
            if plain {
                a.clone()
            } else {
                format!("'{}'", a.replace('\'', "'\\''"))
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// Copy the recording's `ESO` keywords (`HIERARCH ESO ...`) into a product's primary header, as
/// ESO products carry their raw file's, except those that would be wrong in a product: `ESO
/// DPR *` (what the raw exposure is: a product with `DPR TYPE = OBJECT` would be taken for an
/// exposure by tools that classify files by it, and ESO's own P2VM product has none) and `ESO
/// PRO *` (the product's own). Keywords already in `to` are overwritten.
pub fn copy_eso_keywords(from: &Header, to: &mut Header) {
    for k in &from.keywords {
        if k.name.starts_with("ESO ")
            && !k.name.starts_with("ESO DPR ")
            && !k.name.starts_with("ESO PRO ")
        {
            to.set(&k.name, k.value.clone(), &k.comment);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_line_quotes_what_a_shell_would_split() {
        let a: Vec<String> = [
            "gravity-ft",
            "replay",
            "my file.fits",
            "it's",
            "",
            "-o",
            "x",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        assert_eq!(
            command_line_text(&a),
            r"gravity-ft replay 'my file.fits' 'it'\''s' '' -o x"
        );
    }

    #[test]
    fn raw_exposures_are_tagged_as_esos_recipes_take_them() {
        let tag = |dpr_type: Option<&str>, dpr_catg: Option<&str>| {
            let mut h = Header::default();
            if let Some(t) = dpr_type {
                h.set("ESO DPR TYPE", KeyValue::Str(t.into()), "");
            }
            if let Some(c) = dpr_catg {
                h.set("ESO DPR CATG", KeyValue::Str(c.into()), "");
            }
            raw_catg(&h)
        };
        assert_eq!(
            tag(Some("OBJECT,SINGLE"), Some("SCIENCE")),
            "SINGLE_SCI_VIS"
        );
        assert_eq!(tag(Some("OBJECT,SINGLE"), Some("CALIB")), "SINGLE_CAL_VIS");
        assert_eq!(tag(Some("OBJECT,DUAL"), Some("SCIENCE")), "DUAL_SCI_VIS");
        assert_eq!(tag(Some("SKY,SINGLE"), None), "SINGLE_SKY_RAW");
        assert_eq!(tag(Some("PIEZOTF"), Some("CALIB")), "PIEZOTF_RAW");
        assert_eq!(tag(Some("DARK"), None), "DARK_RAW");
        assert_eq!(tag(None, None), "RAW");
    }

    #[test]
    fn keywords_name_inputs_without_their_folders() {
        let dir = std::env::temp_dir().join(format!("gft-prov-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("night.mcap");
        std::fs::write(&f, b"abc").unwrap();
        let p = Provenance::new("calibrate", &["gravity-ft".into(), "calibrate".into()])
            .with_raw(&f, Some(3), "DARK_RAW")
            .with_raw(&f, Some(4), "FLAT_RAW")
            .with_cal(&f, "P2VM")
            .with_param("wave-sign", "auto");
        let mut h = Header::default();
        p.apply(&mut h, "P2VM").unwrap();
        assert_eq!(h.string("ESO PRO REC1 RAW1 NAME"), Some("night.mcap"));
        assert_eq!(h.string("ESO PRO REC1 RAW1 CATG"), Some("DARK_RAW"));
        // Every input has its category (PMOIRED reads every RAWn/CALn CATG).
        assert_eq!(h.string("ESO PRO REC1 RAW2 CATG"), Some("FLAT_RAW"));
        assert_eq!(h.string("ESO PRO REC1 CAL1 CATG"), Some("P2VM"));
        assert_eq!(h.string("ESO PRO REC1 PIPE ID"), Some(DRS_ID));
        assert_eq!(h.string("ESO PRO REC1 CAL1 NAME"), Some("night.mcap"));
        assert_eq!(h.string("ESO PRO REC1 ID"), Some("calibrate"));
        assert_eq!(h.string("ESO PRO REC1 PARAM1 NAME"), Some("wave-sign"));
        assert_eq!(h.string("ESO PRO REC1 PARAM1 VALUE"), Some("auto"));
        assert_eq!(h.string("ESO PRO REC1 PARAM2 NAME"), None);
        assert_eq!(h.string("ESO PRO REC1 DRS ID"), Some(DRS_ID));
        assert_eq!(
            h.string("GRAVITY-FT RAW1 BLAKE3"),
            Some("6437b3ac38465133ffb63b75273a8db548c558465d79db03fd359c6cd5bd9d85")
        );
        assert_eq!(h.string(CMDLINE_KEY), Some("gravity-ft calibrate"));
        assert!(matches!(
            h.keywords
                .iter()
                .find(|k| k.name == "GRAVITY-FT RAW2 EXPOSURE")
                .map(|k| &k.value),
            Some(KeyValue::Int(4))
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
