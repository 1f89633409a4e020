//! `gravity-ft batch` end to end (issue #15): a night reduced in one command equals the
//! standalone subcommands on the same files; a batch killed with SIGKILL and run again ends
//! with the products of an uninterrupted one; shards together equal one batch, also as the
//! tasks of a real Slurm job array; bad files are failed entries with the file's name, the rest
//! is done, and the exit status says so.

mod common;

#[path = "../../tests/it/scratch.rs"]
mod scratch;

use common::{files, fits_without_provenance};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_gravity-ft")
}

fn run_in(dir: &Path, args: &[&str]) -> Output {
    Command::new(bin())
        .current_dir(dir)
        .args(args)
        .output()
        .expect("the gravity-ft binary runs")
}

fn ok_json(dir: &Path, args: &[&str]) -> Value {
    let o = run_in(dir, args);
    assert!(
        o.status.success(),
        "{args:?} failed ({:?}): {}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not JSON ({e}): {}",
            String::from_utf8_lossy(&o.stdout)
        )
    })
}

fn tmpdir(name: &str) -> PathBuf {
    scratch::sweep_dead();
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gravity-ft-batch-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small night log in `dir`: the night scenario with 2 s observations.
fn night(dir: &Path) -> PathBuf {
    let o = run_in(
        dir,
        &[
            "simulate",
            "night",
            "--duration",
            "2",
            "-q",
            "-o",
            "night.mcap",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    dir.join("night.mcap")
}

/// Folders `d/NAME`, each with its own copy of `d/night.mcap`.
fn copies(d: &Path, names: &[&str]) -> Vec<PathBuf> {
    names
        .iter()
        .map(|n| {
            let x = d.join(n);
            std::fs::create_dir_all(&x).unwrap();
            std::fs::copy(d.join("night.mcap"), x.join("night.mcap")).unwrap();
            x
        })
        .collect()
}

/// `batch night.mcap -o OUT -q EXTRA...` in `dir`, its JSON report.
fn batch_json(dir: &Path, extra: &[&str]) -> Value {
    let mut args = vec!["--json", "batch", "night.mcap", "-o", "OUT", "-q"];
    args.extend_from_slice(extra);
    ok_json(dir, &args)
}

/// Copy the tree `from` to `to` (its locks left out).
fn copy_tree(from: &Path, to: &Path) {
    for f in files(from) {
        let dst = to.join(&f);
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(from.join(&f), &dst).unwrap();
    }
}

/// `batch night.mcap -o OUT -q EXTRA...` in `dir`, whatever its outcome.
fn batch_output(dir: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["batch", "night.mcap", "-o", "OUT", "-q"];
    args.extend_from_slice(extra);
    run_in(dir, &args)
}

/// Roles of inputs that are themselves products of the run (`calib/<set>/p2vm.fits`,
/// `piezo.fits`, an observation's `ar.fits` for `--with-ar`): their bytes carry their own
/// provenance (`DATE`, `GRAVITY-FT CMDLINE`), so their checksums and sizes differ from one run
/// to the next with it, while their contents are compared without it file by file.
const PRODUCT_ROLES: [&str; 3] = ["p2vm", "piezo", "ar"];

/// A pretty-printed JSON file (`summary.json`, `batch.json`, `set.json`) with the lines that
/// differ from one run on the same inputs to the next replaced by a placeholder, everything
/// else compared byte for byte: `summary.json`'s provenance (`command_line`, `started`, `host`,
/// at the top level) and, in an input of a [`PRODUCT_ROLES`] role, its checksum and size.
fn json_without_provenance(bytes: &[u8]) -> Vec<u8> {
    let text = std::str::from_utf8(bytes).unwrap();
    let mut role = String::new();
    let mut out = String::new();
    for line in text.lines() {
        let t = line.trim_start();
        let top = line.len() - t.len() == 2;
        if let Some(r) = t.strip_prefix("\"role\": \"") {
            role = r.trim_end_matches(['"', ',']).to_string();
        }
        let provenance = top
            && ["\"command_line\": ", "\"started\": ", "\"host\": "]
                .iter()
                .any(|k| t.starts_with(k));
        let product_digest = PRODUCT_ROLES.contains(&role.as_str())
            && [
                "\"digest\": ",
                "\"blake3\": ",
                "\"sha256\": ",
                "\"bytes\": ",
            ]
            .iter()
            .any(|k| t.starts_with(k));
        if t.starts_with('}') {
            role.clear();
        }
        out.push_str(if provenance || product_digest {
            "(provenance)"
        } else {
            line
        });
        out.push('\n');
    }
    out.into_bytes()
}

/// The provenance cards every FITS product carries (docs/formats.md "Provenance"), read back
/// with the project's reader; returns the number of raw inputs, each named `raw_name` with its
/// BLAKE3.
fn assert_provenance(path: &Path, recipe: &str, catg: &str, raw_name: &str) -> usize {
    let h = gravity_ft::io::fits::read_primary_header(path).unwrap();
    let p = path.display();
    assert_eq!(h.string("ESO PRO CATG"), Some(catg), "{p}");
    assert_eq!(h.string("ESO PRO REC1 ID"), Some(recipe), "{p}");
    assert_eq!(
        h.string("ESO PRO REC1 DRS ID"),
        Some(concat!("gravity-ft/", env!("CARGO_PKG_VERSION"))),
        "{p}"
    );
    assert_eq!(
        h.string("GRAVITY-FT VERSION"),
        Some(env!("CARGO_PKG_VERSION")),
        "{p}"
    );
    let cmd = h.string("GRAVITY-FT CMDLINE").unwrap_or_default();
    assert!(
        cmd.contains(&format!(" {recipe} ")) || cmd.contains(" batch "),
        "{p}: {cmd}"
    );
    let date = h.string("DATE").unwrap_or_default();
    assert!(
        date.len() == 19 && date.starts_with("20"),
        "{p}: DATE {date}"
    );
    let mut n = 0;
    while let Some(name) = h.string(&format!("ESO PRO REC1 RAW{} NAME", n + 1)) {
        assert_eq!(name, raw_name, "{p}");
        let b3 = h.string(&format!("GRAVITY-FT RAW{} BLAKE3", n + 1));
        assert_eq!(b3.map(str::len), Some(64), "{p}");
        n += 1;
    }
    assert!(n > 0, "{p}: no ESO PRO REC1 RAW1 NAME");
    n
}

/// The manifest's entries without what differs between runs (wall time, whether this run
/// did the entry), keyed by identity.
fn entries(manifests: &[PathBuf]) -> BTreeMap<String, Value> {
    let mut out = BTreeMap::new();
    for m in manifests {
        let v: Value = serde_json::from_str(&std::fs::read_to_string(m).unwrap()).unwrap();
        for e in v["entries"].as_array().unwrap() {
            let mut e = e.clone();
            let o = e.as_object_mut().unwrap();
            o.remove("wall_s");
            o.remove("ran");
            // The checksums of the run's own products carry their provenance (PRODUCT_ROLES).
            for c in o
                .get_mut("checksums")
                .and_then(Value::as_array_mut)
                .into_iter()
                .flatten()
            {
                if PRODUCT_ROLES.contains(&c["role"].as_str().unwrap_or("")) {
                    c.as_object_mut().unwrap().remove("digest");
                }
            }
            // A duplicate (the same exposure given twice) shares its identity: the place too.
            let id = format!(
                "{}/{} {}[{}]",
                o["night"], o["identity"], o["path"], o["exposure"]
            );
            assert!(
                out.insert(id.clone(), e).is_none(),
                "{id} twice in {manifests:?}"
            );
        }
    }
    out
}

fn manifests(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with("manifest") && n.ends_with(".json")
        })
        .collect();
    v.sort();
    v
}

/// Two OUTs hold the same products (equal bytes; FITS with DATE blanked) and manifests with
/// the same entries.
fn assert_same_out(a: &Path, b: &Path) {
    let is_manifest = |p: &Path| p.parent() == Some(Path::new("")) || p.components().count() == 1;
    let fa: Vec<PathBuf> = files(a).into_iter().filter(|p| !is_manifest(p)).collect();
    let fb: Vec<PathBuf> = files(b).into_iter().filter(|p| !is_manifest(p)).collect();
    assert_eq!(
        fa,
        fb,
        "the same files in {} and {}",
        a.display(),
        b.display()
    );
    assert!(fa.len() > 20, "{fa:?}");
    for f in &fa {
        let (x, y) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        let ext = f.extension().map(|e| e.to_string_lossy().to_string());
        let (x, y) = match ext.as_deref() {
            Some("fits" | "oifits") => (fits_without_provenance(&x), fits_without_provenance(&y)),
            Some("json") => (json_without_provenance(&x), json_without_provenance(&y)),
            _ => (x, y),
        };
        assert!(
            x == y,
            "{} differs between {} and {}",
            f.display(),
            a.display(),
            b.display()
        );
    }
    assert_eq!(entries(&manifests(a)), entries(&manifests(b)));
}

#[test]
fn a_night_in_one_command_equals_the_standalone_subcommands() {
    let d = tmpdir("night");
    night(&d);
    let r = batch_json(&d, &["--jobs", "2"]);
    // DARK, 4 FLAT, 6 P2VM, WAVE, PIEZOTF and two observations; the SKY is their background.
    assert_eq!(r["done"], 15, "{r}");
    assert_eq!(
        (r["failed"].as_u64(), r["skipped"].as_u64()),
        (Some(0), Some(1))
    );
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("OUT/manifest.json")).unwrap())
            .unwrap();
    let es = m["entries"].as_array().unwrap();
    let obs: Vec<&Value> = es.iter().filter(|e| e["role"] == "OBJECT").collect();
    assert_eq!(obs.len(), 2);
    let set = obs[0]["calib_set"].as_str().unwrap();
    let nightname = obs[0]["night"].as_str().unwrap();
    // The parquet manifest reads back with the same rows (and pyarrow reads it, tests/python).
    assert!(d.join("OUT/manifest.parquet").is_file());

    // The same by hand: calibrate the night, identify its piezo, replay exposure 13, fit.
    ok_json(
        &d,
        &["--json", "calibrate", "night.mcap", "-o", "p2vm.fits"],
    );
    ok_json(
        &d,
        &[
            "--json",
            "identify-piezo",
            "night.mcap",
            "--exposure",
            "type=PIEZOTF",
            "-o",
            "piezo.fits",
        ],
    );
    let calib = d.join("OUT").join(nightname).join("calib").join(set);
    // Every product says what made it and from what (docs/formats.md "Provenance").
    let p2vm_raws = assert_provenance(&d.join("p2vm.fits"), "calibrate", "P2VM", "night.mcap");
    assert_eq!(p2vm_raws, 12, "DARK, 4 FLAT, 6 P2VM, WAVE");
    let batch_p2vm = assert_provenance(&calib.join("p2vm.fits"), "calibrate", "P2VM", "night.mcap");
    assert_eq!(batch_p2vm, 12);
    assert_provenance(
        &d.join("piezo.fits"),
        "identify-piezo",
        "PIEZO_FIT",
        "night.mcap",
    );
    assert_provenance(
        &calib.join("piezo.fits"),
        "identify-piezo",
        "PIEZO_FIT",
        "night.mcap",
    );
    let h = gravity_ft::io::fits::read_primary_header(&calib.join("p2vm.fits")).unwrap();
    let cmd = h.string("GRAVITY-FT CMDLINE").unwrap();
    assert!(
        cmd.contains(" batch ") && cmd.ends_with(&format!("unit={nightname}/calib/{set}")),
        "{cmd}"
    );
    assert_eq!(h.string("ESO PRO REC1 RAW1 CATG"), Some("DARK_RAW"));
    assert!(h.string("ESO ISS CONF STATION1").is_some() && h.string("ESO DPR TYPE").is_none());
    for f in ["p2vm.fits", "piezo.fits"] {
        assert_eq!(
            fits_without_provenance(&std::fs::read(d.join(f)).unwrap()),
            fits_without_provenance(&std::fs::read(calib.join(f)).unwrap()),
            "{f}"
        );
    }
    // The SKY (exposure 13) is the observations' background: as a FITS file for --dark.
    ok_json(
        &d,
        &[
            "--json",
            "extract",
            "night.mcap",
            "--exposure",
            "type=SKY",
            "-o",
            "sky.fits",
        ],
    );
    ok_json(
        &d,
        &[
            "--json",
            "replay",
            "night.mcap",
            "--exposure",
            "14",
            "--p2vm",
            "p2vm.fits",
            "--piezo",
            "piezo.fits",
            "--dark",
            "sky.fits",
            "-o",
            "r13",
            "-q",
        ],
    );
    ok_json(
        &d,
        &[
            "--json",
            "fit-atmosphere",
            "r13/pol.parquet",
            "--window",
            "0",
            "-o",
            "r13-ar.fits",
        ],
    );
    let outdir = d.join("OUT").join(nightname).join(
        obs.iter().find(|e| e["exposure"] == 14).unwrap()["identity"]
            .as_str()
            .unwrap(),
    );
    // The tables know their exposure (docs/formats.md "What a table is of"): the identity
    // that names the OUTDIR, the night that names its folder, in the metadata and the columns.
    let kv = gravity_ft::io::columnar::read_metadata(&outdir.join("residuals.parquet")).unwrap();
    let get = |k: &str| kv.iter().find(|(key, _)| key == k).unwrap().1.clone();
    assert_eq!(
        get("exposure_id"),
        outdir.file_name().unwrap().to_str().unwrap()
    );
    assert_eq!(get("night"), nightname);
    assert_eq!(get("dpr_type"), "OBJECT");
    let table = gravity_ft::io::columnar::read_table(&outdir.join("baselines.parquet")).unwrap();
    let column = |n: &str| table.iter().find(|(m, _)| m == n).unwrap().1.clone();
    assert_eq!(
        column("exposure_id"),
        gravity_ft::io::columnar::ColumnValues::Str(vec![get("exposure_id"); 6])
    );
    assert_eq!(
        column("night"),
        gravity_ft::io::columnar::ColumnValues::Str(vec![nightname.to_string(); 6])
    );
    let manifest = d.join("OUT/manifest.parquet");
    let mkv = gravity_ft::io::columnar::read_metadata(&manifest).unwrap();
    assert_eq!(mkv[0], ("product".to_string(), "manifest".to_string()));
    assert!(
        mkv.contains(&("shard".to_string(), "0/1".to_string())),
        "{mkv:?}"
    );
    for f in [
        "telemetry.parquet",
        "pol.parquet",
        "psd.parquet",
        "residuals.parquet",
        "residuals.csv",
        "baselines.parquet",
        "baselines.csv",
    ] {
        assert!(
            std::fs::read(d.join("r13").join(f)).unwrap() == std::fs::read(outdir.join(f)).unwrap(),
            "{f}: batch and replay differ"
        );
    }
    assert_provenance(
        &d.join("r13-ar.fits"),
        "fit-atmosphere",
        "AR_FIT",
        "pol.parquet",
    );
    assert_provenance(
        &outdir.join("ar.fits"),
        "fit-atmosphere",
        "AR_FIT",
        "pol.parquet",
    );
    assert_provenance(
        &d.join("r13/vis.oifits"),
        "replay",
        "GRAVITY_FT_VIS",
        "night.mcap",
    );
    assert_provenance(
        &outdir.join("vis.oifits"),
        "replay",
        "GRAVITY_FT_VIS",
        "night.mcap",
    );
    let vis = gravity_ft::io::fits::read_primary_header(&d.join("r13/vis.oifits")).unwrap();
    assert_eq!(vis.int("GRAVITY-FT RAW1 EXPOSURE"), Some(14));
    assert_eq!(vis.string("ESO PRO REC1 CAL1 NAME"), Some("p2vm.fits"));
    assert_eq!(vis.string("ESO PRO REC1 CAL3 NAME"), Some("sky.fits"));
    assert!(
        vis.string("GRAVITY-FT CMDLINE")
            .unwrap()
            .contains("replay night.mcap --exposure 14"),
        "{:?}",
        vis.string("GRAVITY-FT CMDLINE")
    );
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(outdir.join("summary.json")).unwrap())
            .unwrap();
    assert!(
        s["command_line"].as_str().unwrap().contains(" batch ")
            && !s["host"].as_str().unwrap().is_empty()
            && s["started"].as_str().unwrap().len() == 19,
        "{s}"
    );
    assert!(
        std::fs::read(d.join("r13-ar.parquet")).unwrap()
            == std::fs::read(outdir.join("ar.parquet")).unwrap(),
        "ar.parquet: batch and fit-atmosphere differ"
    );
    assert!(obs[0]["message"]
        .as_str()
        .unwrap()
        .contains("window shortened from 40 s"));
    // Exposure by exposure: the night's other observation alike.
    ok_json(
        &d,
        &[
            "--json",
            "replay",
            "night.mcap",
            "--exposure",
            "15",
            "--p2vm",
            "p2vm.fits",
            "--piezo",
            "piezo.fits",
            "--dark",
            "sky.fits",
            "-o",
            "r15",
            "-q",
        ],
    );
    ok_json(
        &d,
        &[
            "--json",
            "fit-atmosphere",
            "r15/pol.parquet",
            "--window",
            "0",
            "-o",
            "r15-ar.fits",
        ],
    );
    let outdir15 = d.join("OUT").join(nightname).join(
        obs.iter().find(|e| e["exposure"] == 15).unwrap()["identity"]
            .as_str()
            .unwrap(),
    );
    for (a, b) in [
        ("r15/telemetry.parquet", "telemetry.parquet"),
        ("r15/pol.parquet", "pol.parquet"),
        ("r15/psd.parquet", "psd.parquet"),
        ("r15/residuals.parquet", "residuals.parquet"),
        ("r15/residuals.csv", "residuals.csv"),
        ("r15/baselines.parquet", "baselines.parquet"),
        ("r15/baselines.csv", "baselines.csv"),
        ("r15-ar.parquet", "ar.parquet"),
    ] {
        assert!(
            std::fs::read(d.join(a)).unwrap() == std::fs::read(outdir15.join(b)).unwrap(),
            "exposure 15, {b}: batch and the standalone subcommands differ"
        );
    }

    // Run again: nothing to do, the same manifest entries.
    let again = batch_json(&d, &[]);
    assert_eq!(again["ran"], 0, "{again}");
    assert_eq!(again["done"], 15);
    // The same data by another path (inputs are compared by content): still nothing to do.
    let other = ok_json(
        &d,
        &["--json", "batch", "./night.mcap", "-o", "./OUT", "-q"],
    );
    assert_eq!(other["ran"], 0, "{other}");
    // Another configuration (here --with-ar) is another hash: the observations are redone,
    // each with a second replay through the model fitted on it.
    let with = batch_json(&d, &["--with-ar"]);
    assert_eq!(with["done"], 15, "{with}");
    assert!(with["ran"].as_u64().unwrap() >= 2, "{with}");
    let s: Value = serde_json::from_str(
        &std::fs::read_to_string(outdir.join("with-ar/summary.json")).unwrap(),
    )
    .unwrap();
    assert!(
        s["pd_model"].as_str().unwrap().contains("ar.fits"),
        "{}",
        s["pd_model"]
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// SIGKILL at ten points of a batch (seeded delays spread over its run time: issue #18 item 4
/// asks ten trials), then a rerun: the final OUT equals an uninterrupted batch's, no temporary
/// file or staging folder is left, and the rerun's manifest says what it did (units run when
/// the kill left any; none when it came after the last unit, while the manifest was written).
#[test]
fn a_killed_batch_run_again_ends_as_an_uninterrupted_one() {
    let d = tmpdir("kill");
    night(&d);
    let whole = copies(&d, &["whole"]).remove(0);
    let t0 = std::time::Instant::now();
    batch_json(&whole, &["--jobs", "2"]);
    let t_full = t0.elapsed().as_secs_f64();
    // Points spread over the run, early (calibration) to late (observations): one per tenth,
    // at a seeded place inside it (xorshift, seed 18).
    let mut state: u64 = 18;
    let fractions: Vec<f64> = (0..10)
        .map(|k| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (k as f64 + (state % 1000) as f64 / 1000.0) / 10.0
        })
        .collect();
    let mut killed = 0;
    for (k, frac) in fractions.into_iter().enumerate() {
        // The night log hard-linked, not copied: ten trials would hold ten copies.
        let trial = d.join(format!("trial{k}"));
        std::fs::create_dir_all(&trial).unwrap();
        std::fs::hard_link(d.join("night.mcap"), trial.join("night.mcap")).unwrap();
        let mut child = Command::new(bin())
            .current_dir(&trial)
            .args(["batch", "night.mcap", "-o", "OUT", "-q", "--jobs", "2"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_secs_f64(frac * t_full));
        let _ = child.kill(); // SIGKILL
        let status = child.wait().unwrap();
        // Whether the kill left work: a product of the uninterrupted batch (its top-level
        // manifest apart) missing here. Units are renamed into place whole, so a kill after
        // the last one (while the manifest is written, or the process exits) leaves none.
        let out = trial.join("OUT");
        let present = if out.is_dir() { files(&out) } else { vec![] };
        let work_left = files(&whole.join("OUT"))
            .iter()
            .filter(|p| p.components().count() > 1)
            .any(|p| !present.contains(p));
        let r = batch_json(&trial, &["--jobs", "2"]);
        assert_eq!(r["failed"], 0, "trial {k}: {r}");
        assert_same_out(&whole.join("OUT"), &trial.join("OUT"));
        if !status.success() {
            if work_left {
                // Killed before its last unit: the rerun did the rest, and said so.
                killed += 1;
                assert!(r["ran"].as_u64().unwrap() > 0, "trial {k}: {r}");
            } else {
                // Killed after it: the rerun has nothing to run.
                assert_eq!(r["ran"], 0, "trial {k}: killed after its last unit: {r}");
            }
        }
        // No temporary file or staging folder is left: every product went through a rename.
        assert!(
            files(&trial.join("OUT")).iter().all(|f| {
                let n = f.to_string_lossy();
                !n.contains(".tmp") && !n.contains(".partial-")
            }),
            "trial {k}"
        );
        let _ = std::fs::remove_dir_all(&trial);
    }
    // What a SIGKILL while writing leaves (a writer's temporary file, a staging directory of
    // a dead process) in units without their key files: the rerun removes it and redoes them.
    let planted = copies(&d, &["planted"]).remove(0);
    copy_tree(&whole.join("OUT"), &planted.join("OUT"));
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(planted.join("OUT/manifest.json")).unwrap())
            .unwrap();
    let obs = m["entries"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["role"] == "OBJECT")
        .unwrap()
        .clone();
    let night_dir = planted.join("OUT").join(obs["night"].as_str().unwrap());
    let set_dir = night_dir
        .join("calib")
        .join(obs["calib_set"].as_str().unwrap());
    let id = obs["identity"].as_str().unwrap();
    std::fs::remove_file(set_dir.join("set.json")).unwrap();
    std::fs::write(set_dir.join(".p2vm.fits.4194399-0.tmp"), b"half a file").unwrap();
    std::fs::remove_file(night_dir.join(id).join("batch.json")).unwrap();
    std::fs::create_dir_all(night_dir.join(format!(".{id}.partial-4194399/plots"))).unwrap();
    let r = batch_json(&planted, &["--jobs", "2"]);
    assert!(
        r["ran"].as_u64().unwrap() >= 14,
        "the set and its observations redone: {r}"
    );
    assert_same_out(&whole.join("OUT"), &planted.join("OUT"));
    // The last tenth may end before its signal; most must not (the run times vary by tens
    // of per cent on a shared machine).
    eprintln!("{killed} of 10 trials killed before their last unit ({t_full:.2} s)");
    assert!(
        killed >= 6,
        "only {killed} of 10 trials were killed before their last unit ({t_full:.2} s)"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// `--shard 0/2` and `--shard 1/2` at the same time on one OUT equal one batch, every exposure
/// in exactly one shard's manifest.
#[test]
fn two_shards_at_once_equal_one_batch() {
    let d = tmpdir("shards");
    night(&d);
    let [one, two]: [PathBuf; 2] = copies(&d, &["one", "two"]).try_into().unwrap();
    batch_json(&one, &["--jobs", "1"]);
    let shard = |i: usize| {
        let part = format!("{i}/2");
        batch_output(&two, &["--jobs", "1", "--shard", &part])
    };
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| shard(0));
        let b = s.spawn(|| shard(1));
        (a.join().unwrap(), b.join().unwrap())
    });
    for o in [&a, &b] {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let m = manifests(&two.join("OUT"));
    assert_eq!(m.len(), 2, "{m:?}");
    for x in &m {
        assert!(
            entries(std::slice::from_ref(x)).len() >= 5,
            "{x:?}: a shard with little work"
        );
    }
    assert_same_out(&one.join("OUT"), &two.join("OUT"));

    // Two whole batches at once on one OUT: the locks let each unit be done by one of them
    // (the other finds it done), so the units done add up to one batch's.
    let both = copies(&d, &["both"]).remove(0);
    let whole = || batch_output(&both, &["--json", "--jobs", "2"]);
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(whole);
        let b = s.spawn(whole);
        (a.join().unwrap(), b.join().unwrap())
    });
    let mut ran = 0;
    for o in [&a, &b] {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(r["done"], 15, "{r}");
        ran += r["ran"].as_u64().unwrap();
    }
    assert_eq!(
        ran, 15,
        "each exposure done by exactly one of the two batches"
    );
    assert_same_out(&one.join("OUT"), &both.join("OUT"));
    let _ = std::fs::remove_dir_all(&d);
}

/// Bad files among good ones: a truncated and a corrupt FITS are failed entries naming the
/// file, an observation whose night has no calibrations is skipped with the reason, the rest
/// is done, and the exit status is 3 with a count on stderr.
#[test]
fn bad_files_fail_alone_and_the_exit_status_says_so() {
    let d = tmpdir("faults");
    night(&d);
    let inputs = d.join("inputs");
    std::fs::create_dir_all(inputs.join("sub")).unwrap();
    // Archives are often links into storage: the night log is a symbolic link.
    std::os::unix::fs::symlink(d.join("night.mcap"), inputs.join("night.mcap")).unwrap();
    // An observation alone in a folder, of another night: no calibration set there.
    let o = run_in(
        &d,
        &[
            "simulate",
            "observation",
            "--duration",
            "1",
            "--start",
            "2026-12-20T03:00:00",
            "-q",
            "-o",
            "inputs/sub/alone.fits",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let good = std::fs::read(inputs.join("sub/alone.fits")).unwrap();
    std::fs::write(inputs.join("sub/truncated.fits"), &good[..good.len() / 2]).unwrap();
    let mut corrupt = good[..2880].to_vec();
    corrupt.extend(std::iter::repeat_n(0x5a_u8, 10_000));
    std::fs::write(inputs.join("sub/corrupt.fits"), &corrupt).unwrap();
    let o = run_in(&d, &["--json", "batch", "inputs", "-o", "OUT", "-q"]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("2 of "), "a count on stderr: {err}");
    let r: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["failed"], 2, "{r}");
    let m = entries(&manifests(&d.join("OUT")));
    let failed: Vec<&Value> = m.values().filter(|e| e["status"] == "failed").collect();
    assert_eq!(failed.len(), 2);
    for e in &failed {
        let p = e["path"].as_str().unwrap();
        assert!(
            p.ends_with("truncated.fits") || p.ends_with("corrupt.fits"),
            "{e}"
        );
        assert!(!e["message"].as_str().unwrap().is_empty());
    }
    // The lone observation's night (of the 19th) has no calibration: skipped, with the
    // reason; the SKY is a background. Everything else is done.
    assert_eq!(r["done"], 15, "{r}");
    assert_eq!(r["skipped"], 2, "{r}");
    let alone = m
        .values()
        .find(|e| e["path"].as_str().unwrap().ends_with("alone.fits"))
        .unwrap();
    assert_eq!(alone["night"], "2026-12-19");
    assert_eq!(alone["status"], "skipped");
    assert!(
        alone["message"]
            .as_str()
            .unwrap()
            .contains("no calibration set of its setup"),
        "{alone}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// Stops the test's one-node Slurm however the test ends.
struct Cluster(PathBuf);

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg(repo().join("scripts/slurm/cluster.sh"))
            .arg("stop")
            .arg(&self.0)
            .output();
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn on_path(cmd: &str) -> bool {
    std::env::var_os("PATH")
        .is_some_and(|p| std::env::split_paths(&p).any(|d| d.join(cmd).is_file()))
}

/// A four-task Slurm job array (a real one-node Slurm, `scripts/slurm/cluster.sh`, started and
/// stopped here) over a small simulated archive: the union of the shards' products and manifests equals one
/// single-process batch's, no exposure done twice or missed. Skipped (with a message) where
/// Slurm is not installed, except in CI, which installs it (`.ci/run`).
#[test]
fn a_slurm_job_array_equals_one_batch() {
    let root = std::process::Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| o.stdout.starts_with(b"0"));
    if !(on_path("sbatch") && on_path("slurmctld") && on_path("munged") && root) {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must run the Slurm test: .ci/run installs slurm-wlm and munge"
        );
        eprintln!("skipped: no Slurm here (apt-get install slurm-wlm munge, as root)");
        return;
    }
    // A small archive (two nights, each calibrated, with its observations), read by both
    // batches from the same relative place, so that their products name the same inputs.
    let d = tmpdir("slurm");
    let o = run_in(&d, &["simulate", "archive", "-q", "-o", "arc"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (one, array) = (d.join("one"), d.join("array"));
    for x in [&one, &array] {
        std::fs::create_dir_all(x).unwrap();
    }
    let r = ok_json(
        &one,
        &[
            "--json", "batch", "../arc", "-o", "OUT", "-q", "--jobs", "1",
        ],
    );
    assert!(r["done"].as_u64().unwrap() >= 30, "two nights: {r}");

    // The munge socket's path must stay short: the cluster lives in /tmp.
    let cluster = Cluster(PathBuf::from(format!(
        "/tmp/gft-slurm-{}",
        std::process::id()
    )));
    std::fs::create_dir_all(&cluster.0).unwrap();
    let o = Command::new("bash")
        .arg(repo().join("scripts/slurm/cluster.sh"))
        .arg("start")
        .arg(&cluster.0)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "cluster.sh start: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let o = Command::new("sbatch")
        .current_dir(&array)
        .env("SLURM_CONF", cluster.0.join("slurm.conf"))
        .env("GRAVITY_FT", bin())
        .args(["--wait", "--array=1-4"])
        .arg(format!("--output={}/task-%a.out", cluster.0.display()))
        .arg(repo().join("scripts/slurm/batch.sbatch"))
        .args(["../arc", "-o", "OUT", "-q", "--jobs", "1"])
        .output()
        .unwrap();
    let logs: String = (1..=4)
        .map(|i| {
            std::fs::read_to_string(cluster.0.join(format!("task-{i}.out"))).unwrap_or_default()
        })
        .collect();
    assert!(
        o.status.success(),
        "sbatch: {}{}\n{logs}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    // Four tasks, shards 0/4..3/4 from SLURM_ARRAY_TASK_ID − MIN of COUNT (the array is 1-4).
    let m = manifests(&array.join("OUT"));
    let names: Vec<String> = m
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().to_string())
        .collect();
    assert_eq!(
        names,
        (0..4)
            .map(|i| format!("manifest-shard-{i}-of-4.json"))
            .collect::<Vec<_>>(),
        "{logs}"
    );
    assert_same_out(&one.join("OUT"), &array.join("OUT"));
    drop(cluster);
    let _ = std::fs::remove_dir_all(&d);
}

/// `simulate archive --faults` (both formats) through `batch`: each damaged file is one failed
/// entry whose message names it, the night without calibrations has its observations skipped
/// with the reason, SKYs are backgrounds, everything else is done; exit status 3. The
/// expectations come from the archive's own description, `archive.json`.
#[test]
fn an_archive_with_faults_is_reduced_around_them() {
    for format in ["mcap", "fits"] {
        let d = tmpdir(&format!("archive-{format}"));
        let o = run_in(
            &d,
            &[
                "simulate", "archive", "--faults", "--format", format, "-q", "-o", "arc",
            ],
        );
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let arc: Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("arc/archive.json")).unwrap())
                .unwrap();
        let o = run_in(&d, &["--json", "batch", "arc", "-o", "OUT", "-q"]);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert_eq!(o.status.code(), Some(3), "{format}: {err}");
        let m = entries(&manifests(&d.join("OUT")));
        let find = |file: &str, k: &Value| {
            let want = d.join("arc").join(file);
            m.values()
                .find(|e| {
                    Path::new(e["path"].as_str().unwrap()) == Path::new("arc").join(file)
                        && (k.is_null() || e["exposure"] == *k)
                })
                .unwrap_or_else(|| panic!("{format}: no entry for {}", want.display()))
        };
        let (mut failed, mut expected) = (0, 0);
        for night in arc["nights"].as_array().unwrap() {
            let no_calib = night["calibrations_missing"].as_bool().unwrap();
            for x in night["exposures"].as_array().unwrap() {
                expected += 1;
                // A damaged file is one entry, whatever exposure it was to hold.
                let k = if x["fault"].is_null() {
                    x["exposure_in_file"].clone()
                } else {
                    Value::Null
                };
                let e = find(x["file"].as_str().unwrap(), &k);
                let kind = x["dpr_type"].as_str().unwrap();
                let want = if !x["fault"].is_null() {
                    failed += 1;
                    assert!(
                        e["message"]
                            .as_str()
                            .unwrap()
                            .contains(x["file"].as_str().unwrap()),
                        "{format}: the message names the file: {e}"
                    );
                    "failed"
                } else if kind.starts_with("SKY") || (no_calib && kind.starts_with("OBJECT")) {
                    "skipped"
                } else {
                    "done"
                };
                assert_eq!(e["status"], want, "{format}: {x} → {e}");
            }
        }
        assert!(failed >= 2, "{format}: the faults are there");
        assert_eq!(m.len(), expected, "{format}: one entry per exposure");
        assert!(
            err.contains(&format!("{failed} of {expected} exposures failed")),
            "{err}"
        );
        let _ = std::fs::remove_dir_all(&d);
    }
}

/// `gravity-ft report` (issue #16) over a batch of a simulated archive: 3 nights of 14
/// observations (seed 1: two UT nights at 909 and 303 Hz, one AT night at 909, 303 and 97 Hz;
/// checked from `archive.json` before anything else). tests/python/check_report.py then holds
/// the report against independent expectations:
///
/// - photons per telescope per second against K: slope −0.4 dex per magnitude within 0.02 per
///   telescope type, and the UT/AT ratio at equal K the collecting areas' (8/1.8)² within 10 %
///   (measured: −0.407 AT, −0.401 UT; 19.82 against 19.75);
/// - S/N against photons: point sources tracked > 80 %, the median S/N over `sensitivity`'s
///   V = 1 curve at the same photons and rate, within [0.5, 1.0]. Above: the simulator's
///   instrumental contrast is 0.93 ± 0.02 (< 1, so no point may sit above the curve). Below:
///   the S/N is V·(the V = 1 curve) in both noise regimes, and V here is the contrast times the
///   loss to the residual jitter, exp(−σ²/2), which at the 400 nm that the archive's worst
///   conditions (τ0 down to 2 ms on UTs with vibrations; the paper's > 380 nm below 3 ms) reach
///   is 0.93·0.55 ≈ 0.5 (measured: 0.67–0.92, median 0.86, 153 points);
/// - residual against S/N: each baseline row is its own replay's residuals.parquet exposure
///   row, exactly;
/// - docs/report.md's DuckDB and polars queries agree with each other and with nights.parquet;
/// - report.html parses as strict HTML5 with every figure embedded;
/// - the report of the batch run as two shards into one OUT equals the whole batch's.
///
/// And the bad inputs: a folder that is not a batch output, an existing report without
/// `--force`.
#[test]
fn report_of_an_archive_holds_the_papers_figures() {
    let Some(py) = std::env::var_os("GRAVITY_FT_PYTHON") else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must set GRAVITY_FT_PYTHON"
        );
        eprintln!("GRAVITY_FT_PYTHON not set: skipped");
        return;
    };
    let d = tmpdir("report");
    let o = run_in(
        &d,
        &[
            "simulate",
            "archive",
            "--nights",
            "3",
            "--observations-per-night",
            "14",
            "--seed",
            "1",
            "-q",
            "-o",
            "arc",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let archive: Value =
        serde_json::from_slice(&std::fs::read(d.join("arc/archive.json")).unwrap()).unwrap();
    let nights = archive["nights"].as_array().unwrap();
    let obs: Vec<&Value> = nights
        .iter()
        .flat_map(|n| n["exposures"].as_array().unwrap())
        .filter(|e| e["label"] == "OBJECT")
        .collect();
    let kinds: std::collections::BTreeSet<&str> = nights
        .iter()
        .map(|n| n["telescope"].as_str().unwrap())
        .collect();
    let rates: std::collections::BTreeSet<i64> = obs
        .iter()
        .map(|e| e["rate_hz"].as_f64().unwrap() as i64)
        .collect();
    assert!(
        nights.len() >= 3 && obs.len() >= 40,
        "{} observations",
        obs.len()
    );
    assert_eq!(kinds.len(), 2, "AT and UT nights: {kinds:?}");
    assert_eq!(rates.len(), 3, "three frame rates: {rates:?}");

    let common = ["--tables", "minimal", "--no-plots", "--jobs", "2", "-q"];
    let batch = |out: &str, extra: &[&str]| {
        let mut args = vec!["batch", "arc", "-o", out];
        args.extend_from_slice(&common);
        args.extend_from_slice(extra);
        let o = run_in(&d, &args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    batch("OUT", &[]);
    batch("SHARDED", &["--shard", "0/2"]);
    batch("SHARDED", &["--shard", "1/2"]);
    let r = ok_json(&d, &["--json", "report", "OUT", "-o", "REPORT", "-q"]);
    assert_eq!(r["exposures"].as_u64(), Some(obs.len() as u64), "{r}");
    assert_eq!(r["failed"], 0, "{r}");
    let rs = ok_json(&d, &["--json", "report", "SHARDED", "-o", "REPORT2", "-q"]);
    assert_eq!(rs["manifests"].as_array().unwrap().len(), 2, "{rs}");

    let o = Command::new(&py)
        .arg(repo().join("tests/python/check_report.py"))
        .args(["REPORT", "OUT", "arc/archive.json", "REPORT2"])
        .args(["--snr-ratio", "0.5", "1.0"])
        .current_dir(&d)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    eprintln!("check_report: {}", text.trim());

    // Not a batch output; an existing report without --force.
    let o = run_in(&d, &["report", "arc", "-o", "R3"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("arc") && err.contains("manifest"),
        "{err}"
    );
    assert!(!d.join("R3").exists());
    let o = run_in(&d, &["report", "OUT", "-o", "REPORT"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--force"), "{err}");
    // A replayed exposure whose summary.json is damaged: an error naming the file, and the
    // earlier report left as it was (nothing half-written).
    let before = std::fs::read(d.join("REPORT/exposures.parquet")).unwrap();
    let victim = files(&d.join("OUT"))
        .into_iter()
        .find(|f| f.ends_with("summary.json"))
        .unwrap();
    std::fs::write(d.join("OUT").join(&victim), b"{ not json").unwrap();
    let o = run_in(&d, &["report", "OUT", "-o", "REPORT", "--force"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains(&*victim.to_string_lossy()) && err.contains("JSON"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(d.join("REPORT/exposures.parquet")).unwrap(),
        before
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// A tmpfs mounted at `dir` for the length of a test (root only), unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, options: &str) -> Option<Tmpfs> {
        std::fs::create_dir_all(dir).unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", options, "tmpfs"])
            .arg(dir)
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Tmpfs(dir.to_path_buf()))
    }

    fn remount(&self, options: &str) {
        let s = Command::new("mount")
            .args(["-o", &format!("remount,{options}")])
            .arg(&self.0)
            .status()
            .unwrap();
        assert!(s.success(), "remount {options}");
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// Faults of the disk during a batch (issue #18 item 4), on a small tmpfs: full, the batch
/// fails with the cause in its messages and leaves no partial product (no temporary file, no
/// staging folder; every product there is whole: the same as an undisturbed batch's); with
/// space again, the same command completes and OUT equals the undisturbed batch's. Read-only,
/// it is an error naming OUT before any work. Needs root (mount), as `.ci/run` runs; skipped
/// with a message otherwise.
#[cfg(target_os = "linux")]
#[test]
fn a_full_or_read_only_disk_is_a_clear_error() {
    let d = tmpdir("disk");
    night(&d);
    let reference = batch_output(&d, &[]);
    assert!(
        reference.status.success(),
        "{}",
        String::from_utf8_lossy(&reference.stderr)
    );
    let Some(fs) = Tmpfs::mount(&d.join("mnt"), "size=3m") else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI runs as root: mount must work"
        );
        eprintln!("skipped: cannot mount a tmpfs (not root)");
        return;
    };
    // The same command line inside the tmpfs as outside (the summaries name their inputs as
    // given): the night log by a symbolic link, OUT by the same name.
    let mnt = d.join("mnt");
    std::os::unix::fs::symlink(d.join("night.mcap"), mnt.join("night.mcap")).unwrap();
    let run = |out: &str| run_in(&mnt, &["batch", "night.mcap", "-o", out, "-q"]);
    // Full.
    let o = run("OUT");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "a batch into 3 MB succeeded");
    let said = err.contains("No space left") || err.contains("space");
    let manifest = std::fs::read_to_string(d.join("mnt/OUT/manifest.json")).unwrap_or_default();
    assert!(
        said || manifest.contains("No space left"),
        "{err}\n{manifest}"
    );
    let partial: Vec<PathBuf> = files(&d.join("mnt"))
        .into_iter()
        .filter(|f| {
            let n = f.to_string_lossy();
            n.ends_with(".tmp") || n.contains(".partial-") || n.contains(".old-")
        })
        .collect();
    assert!(partial.is_empty(), "left behind: {partial:?}");
    for f in files(&d.join("mnt/OUT")) {
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        if f.components().count() == 1 || name == "batch.json" || name == "set.json" {
            continue; // the manifest and the units' keys say what this run did
        }
        let (x, y) = (
            std::fs::read(d.join("mnt/OUT").join(&f)).unwrap(),
            std::fs::read(d.join("OUT").join(&f)).unwrap_or_default(),
        );
        let same = match f.extension().and_then(|e| e.to_str()) {
            Some("fits" | "oifits") => fits_without_provenance(&x) == fits_without_provenance(&y),
            Some("json") => json_without_provenance(&x) == json_without_provenance(&y),
            _ => x == y,
        };
        assert!(same, "{} is not whole", f.display());
    }
    // Space again: the same command completes what is missing.
    fs.remount("size=200m");
    let o = run("OUT");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_same_out(&d.join("OUT"), &d.join("mnt/OUT"));
    // Read-only: an error naming OUT, nothing done.
    fs.remount("ro");
    let o = run("OUT2");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("OUT2") && err.contains("Read-only"),
        "{err}"
    );
    assert!(!mnt.join("OUT2").exists());
    drop(fs);
    let _ = std::fs::remove_dir_all(&d);
}
