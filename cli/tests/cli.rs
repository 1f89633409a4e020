//! Integration tests of the `gravity-ft` executable: the `sensitivity` subcommand (paper Sect.
//! "sec:results", subsections "Sensitivity" and "Signal-to-noise ratio", Sect. "sec:conclusion")
//! and the output policy of DESIGN.md §7 (`--json` on stdout, human text on stderr, errors with a
//! message and a non-zero exit, never a panic).

mod common;

#[path = "../../tests/it/scratch.rs"]
mod scratch;

use serde_json::Value;
use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
        .args(args)
        .output()
        .expect("the gravity-ft binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs with `--json`, checks success and that stdout is JSON and nothing else.
fn run_json(args: &[&str]) -> Value {
    let o = run(args);
    assert!(o.status.success(), "{args:?} failed: {}", stderr(&o));
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not JSON ({e}): {}",
            String::from_utf8_lossy(&o.stdout)
        )
    })
}

fn num(v: &Value, path: &[&str]) -> f64 {
    let mut x = v;
    for k in path {
        x = &x[*k];
    }
    x.as_f64()
        .unwrap_or_else(|| panic!("{path:?} is not a number in {v}"))
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

/// Fails on a panic message or an empty explanation: bad input must be reported, not crash.
fn assert_clean_failure(o: &Output, must_mention: &[&str]) {
    let err = stderr(o);
    assert!(
        !o.status.success(),
        "expected failure, got success; stderr: {err}"
    );
    assert!(o.status.code().is_some(), "killed by a signal: {err}");
    assert!(
        !err.contains("panicked"),
        "panic instead of an error: {err}"
    );
    assert!(
        o.stdout.is_empty(),
        "nothing on stdout on error: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    for m in must_mention {
        assert!(err.contains(m), "stderr does not mention {m:?}: {err}");
    }
}

#[test]
fn kmag_10_ut_909hz_json_numbers() {
    let v = run_json(&[
        "sensitivity",
        "--kmag",
        "10",
        "--telescope",
        "ut",
        "--rate",
        "909",
        "--json",
    ]);
    assert_eq!(v["command"], "sensitivity");
    assert_eq!(num(&v, &["query", "kmag"]), 10.0);
    assert_eq!(v["params"]["telescope"], "UT");
    // 9.537e8 ph/s at K = 0 (2MASS zero point, 2.0–2.4 µm, 8 m, 1 %) → 9.537e4 at K = 10.
    let per_s = num(&v, &["photons_per_s"]);
    assert!(rel(per_s, 9.537e4) < 1e-3, "{per_s}");
    let per_dit = num(&v, &["photons_per_dit"]);
    assert!(rel(per_dit, per_s / 909.0) < 1e-12, "{per_dit}");
    assert!(rel(num(&v, &["photons_per_tau0"]), per_s * 0.01) < 1e-12);
    // σ_sky = 4 ADU (paper, 909 Hz), γ = 7: S/N = N / √(3 (N + 36·(4/7)²)).
    assert_eq!(v["sigma_sky_source"], "measured");
    assert_eq!(num(&v, &["sigma_sky_adu"]), 4.0);
    let snr = per_dit / (3.0 * (per_dit + 36.0 * 16.0 / 49.0)).sqrt();
    assert!(rel(num(&v, &["snr_per_dit"]), snr) < 1e-9, "{v}");
    assert!((snr - 5.608).abs() < 1e-3);
    assert!(
        rel(
            num(&v, &["snr_photon_only_per_dit"]),
            (per_dit / 3.0).sqrt()
        ) < 1e-9
    );
    let k1 = num(&v, &["limits", "kmag_one_photon_per_tau0"]);
    assert!((k1 - 17.45).abs() < 0.01, "{k1}");
}

#[test]
fn photons_per_tau0_gives_the_paper_limiting_magnitude() {
    // Sect. "sec:conclusion": 1 photon per τ0 = 10 ms per UT, 1 % throughput → K = 17.5.
    let v = run_json(&["sensitivity", "--photons-per-tau0", "1", "--json"]);
    let k = num(&v, &["kmag"]);
    assert!((k - 17.5).abs() < 0.2, "{k}");
    assert!((k - 17.45).abs() < 0.01, "{k}");
    assert_eq!(num(&v, &["query", "photons_per_tau0"]), 1.0);
    assert!(rel(num(&v, &["photons_per_tau0"]), 1.0) < 1e-9);
    // A longer coherence time collects more photons: one photon per 20 ms is 0.75 mag fainter.
    let v20 = run_json(&[
        "sensitivity",
        "--photons-per-tau0",
        "1",
        "--tau0-ms",
        "20",
        "--json",
    ]);
    assert!((num(&v20, &["kmag"]) - k - 2.5 * 2f64.log10()).abs() < 1e-9);
}

#[test]
fn at_ut_ratio_off_axis_and_rates() {
    let ut = run_json(&["sensitivity", "--kmag", "8", "--json"]);
    let at = run_json(&["--json", "sensitivity", "--kmag", "8", "--telescope", "AT"]);
    let ratio = num(&ut, &["photons_per_s"]) / num(&at, &["photons_per_s"]);
    assert!(rel(ratio, (8.0f64 / 1.8).powi(2)) < 1e-9, "{ratio}");
    let off = run_json(&["sensitivity", "--kmag", "8", "--off-axis", "--json"]);
    assert!(
        rel(
            num(&off, &["photons_per_s"]) / num(&ut, &["photons_per_s"]),
            2.0
        ) < 1e-12
    );
    assert_eq!(off["params"]["on_axis"], false);
    let on = run_json(&["sensitivity", "--kmag", "8", "--on-axis", "--json"]);
    assert_eq!(num(&on, &["photons_per_s"]), num(&ut, &["photons_per_s"]));
    // 97 Hz: σ_sky 8 ADU measured; 500 Hz: interpolated between 4 and 5 ADU.
    let slow = run_json(&["sensitivity", "--kmag", "8", "--rate", "97", "--json"]);
    assert_eq!(num(&slow, &["sigma_sky_adu"]), 8.0);
    let mid = run_json(&["sensitivity", "--kmag", "8", "--rate", "500", "--json"]);
    assert_eq!(mid["sigma_sky_source"], "interpolated");
    let s = num(&mid, &["sigma_sky_adu"]);
    assert!(s > 4.0 && s < 5.0, "{s}");
    // A DIT shorter than the frame period collects proportionally fewer photons.
    let short = run_json(&["sensitivity", "--kmag", "8", "--dit-ms", "0.5", "--json"]);
    assert!(
        rel(
            num(&short, &["photons_per_dit"]),
            num(&ut, &["photons_per_s"]) * 5e-4
        ) < 1e-12
    );
}

#[test]
fn human_text_on_stderr_only() {
    let o = run(&["sensitivity", "--kmag", "10"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(o.stdout.is_empty(), "without --json stdout stays empty");
    let err = stderr(&o);
    assert!(err.contains("S/N") && err.contains("photons"), "{err}");
    // With --json the same text still goes to stderr, and stdout is only the JSON.
    let o = run(&["sensitivity", "--kmag", "10", "--json"]);
    assert!(stderr(&o).contains("S/N"));
    assert!(serde_json::from_slice::<Value>(&o.stdout).is_ok());
}

#[test]
fn negative_throughput_is_a_clear_error() {
    let o = run(&[
        "sensitivity",
        "--kmag",
        "10",
        "--throughput",
        "-0.01",
        "--json",
    ]);
    assert_clean_failure(&o, &["--throughput", "-0.01", "(0, 1]"]);
    let o = run(&["sensitivity", "--kmag", "10", "--throughput=-0.01"]);
    assert_clean_failure(&o, &["throughput"]);
}

#[test]
fn unknown_telescope_is_a_clear_error() {
    let o = run(&[
        "sensitivity",
        "--kmag",
        "10",
        "--telescope",
        "vlt",
        "--json",
    ]);
    assert_clean_failure(&o, &["vlt", "--telescope", "ut", "at"]);
}

#[test]
fn other_bad_inputs_fail_cleanly() {
    // Neither a magnitude nor a photon count.
    assert_clean_failure(&run(&["sensitivity", "--json"]), &["--kmag"]);
    // Both.
    let o = run(&["sensitivity", "--kmag", "10", "--photons-per-tau0", "1"]);
    assert_clean_failure(&o, &["--photons-per-tau0"]);
    assert_clean_failure(
        &run(&["sensitivity", "--kmag", "10", "--on-axis", "--off-axis"]),
        &["--off-axis"],
    );
    assert_clean_failure(
        &run(&["sensitivity", "--photons-per-tau0", "0"]),
        &["--photons-per-tau0"],
    );
    assert_clean_failure(
        &run(&["sensitivity", "--kmag", "10", "--rate", "0"]),
        &["--rate", "frame_rate_hz"],
    );
    assert_clean_failure(
        &run(&["sensitivity", "--kmag", "10", "--visibility", "1.5"]),
        &["--visibility", "(0, 1]"],
    );
    assert_clean_failure(
        &run(&["sensitivity", "--kmag", "10", "--dit-ms", "5"]),
        &["--dit-ms", "frame period"],
    );
    assert_clean_failure(&run(&["sensitivity", "--kmag", "ten"]), &["--kmag"]);
    assert_clean_failure(&run(&["sensitivity", "--kmag", "nan"]), &["kmag"]);
    assert_clean_failure(&run(&["frobnicate"]), &["frobnicate"]);
}

#[test]
fn help_names_units() {
    let o = run(&["sensitivity", "--help"]);
    assert!(o.status.success());
    let h = String::from_utf8_lossy(&o.stdout);
    for needle in [
        "(Hz)",
        "(ms)",
        "(ADU RMS)",
        "(µm)",
        "FRACTION",
        "beam splitter",
        "Unit Telescope",
    ] {
        assert!(h.contains(needle), "help lacks {needle:?}:\n{h}");
    }
    let o = run(&["--help"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("sensitivity"));
}

// ---- simulate and info ------------------------------------------------------------------

fn tmpdir(name: &str) -> std::path::PathBuf {
    scratch::sweep_dead();
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("gravity-ft-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn simulate_then_info_describes_the_exposure() {
    let d = tmpdir("sim");
    let obs = d.join("obs.fits");
    let s = run_json(&[
        "--json",
        "simulate",
        "observation",
        "--preset",
        "at-good",
        "--duration",
        "1",
        "-q",
        "-o",
        obs.to_str().unwrap(),
    ]);
    assert_eq!(s["exposures"][0]["frames"], 909);
    assert!(s["exposures"][0]["tracking_fraction"].as_f64().unwrap() > 0.9);
    assert!(d.join("obs.truth.fits").exists());
    let i = run_json(&["--json", "info", obs.to_str().unwrap()]);
    let e = &i["exposures"][0];
    assert_eq!(e["dpr_type"], "OBJECT");
    assert_eq!(e["frames"], 909);
    assert_eq!(e["channels"], 6);
    assert_eq!(e["regions"].as_array().unwrap().len(), 24);
    assert_eq!(e["regions"][0]["regname"], "34-A-C");
    assert_eq!(e["regions"][4]["baseline"], "23");
    assert_eq!(e["regions"][4]["sign"], -1);
    assert!((e["rate_hz"].as_f64().unwrap() - 909.0).abs() < 0.5);
    let cols: Vec<&str> = e["opdc_columns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap())
        .collect();
    for c in [
        "TIME",
        "STATE",
        "OPD",
        "PIEZO_DL_OFFSET",
        "VLTI_DL_OFFSET",
        "STEPS",
        "BASELINE_STATE",
    ] {
        assert!(cols.contains(&c), "{c} missing from {cols:?}");
    }
    // Products are not overwritten without --force.
    let again = run(&[
        "simulate",
        "observation",
        "--duration",
        "1",
        "-q",
        "-o",
        obs.to_str().unwrap(),
    ]);
    assert!(!again.status.success());
    assert!(stderr(&again).contains("--force"), "{}", stderr(&again));
}

#[test]
fn simulate_is_deterministic_for_a_seed() {
    let d = tmpdir("det");
    let a = d.join("a.fits");
    let b = d.join("b.fits");
    for p in [&a, &b] {
        let o = run(&[
            "simulate",
            "observation",
            "--duration",
            "0.5",
            "--seed",
            "7",
            "-q",
            "-o",
            p.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    assert_eq!(
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        "same seed, different files"
    );
    let c = d.join("c.fits");
    let o = run(&[
        "simulate",
        "observation",
        "--duration",
        "0.5",
        "--seed",
        "8",
        "-q",
        "-o",
        c.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    assert_ne!(
        std::fs::read(&a).unwrap(),
        std::fs::read(&c).unwrap(),
        "the seed changes nothing"
    );
}

#[test]
fn simulate_calibration_scenarios_and_modes() {
    let d = tmpdir("cal");
    let cases: [(&[&str], &str, usize, usize); 6] = [
        (&["flat", "--beam", "3"], "FLAT", 24, 6),
        (&["p2vm", "--pair", "24"], "P2VM", 24, 6),
        (&["piezotf", "--split", "--nx", "2"], "PIEZOTF", 48, 6),
        (&["vltitf"], "VLTITF", 24, 6),
        (&["wave"], "WAVE", 24, 6),
        (&["dark", "--nwave", "5", "--integer-pixels"], "DARK", 24, 5),
    ];
    for (k, (extra, dpr, regions, channels)) in cases.iter().enumerate() {
        let f = d.join(format!("f{k}.fits"));
        let mut args = vec!["simulate"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--duration", "0.5", "-q", "-o", f.to_str().unwrap()]);
        let o = run(&args);
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        let i = run_json(&["--json", "info", f.to_str().unwrap()]);
        let e = &i["exposures"][0];
        assert_eq!(e["dpr_type"], *dpr);
        assert_eq!(e["regions"].as_array().unwrap().len(), *regions);
        assert_eq!(e["channels"], *channels);
    }
}

#[test]
fn simulate_and_info_reject_bad_input() {
    let d = tmpdir("bad");
    let f = d.join("x.fits");
    for (args, needle) in [
        (
            vec!["simulate", "flat", "-o", f.to_str().unwrap()],
            "--beam",
        ),
        (
            vec![
                "simulate",
                "p2vm",
                "--pair",
                "55",
                "-o",
                f.to_str().unwrap(),
            ],
            "--pair",
        ),
        (
            vec![
                "simulate",
                "observation",
                "--preset",
                "nope",
                "-o",
                f.to_str().unwrap(),
            ],
            "preset",
        ),
        (vec!["simulate", "night", "-o", f.to_str().unwrap()], "MCAP"),
        (
            vec!["info", d.join("missing.fits").to_str().unwrap()],
            "no such file",
        ),
    ] {
        let o = run(&args);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(stderr(&o).contains(needle), "{args:?}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{args:?} panicked");
    }
    // A truncated file is a clear error naming it.
    let good = d.join("good.fits");
    assert!(run(&[
        "simulate",
        "dark",
        "--duration",
        "0.3",
        "-q",
        "-o",
        good.to_str().unwrap()
    ])
    .status
    .success());
    let bytes = std::fs::read(&good).unwrap();
    let cut = d.join("cut.fits");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let o = run(&["info", cut.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("cut.fits"), "{}", stderr(&o));
}

#[test]
fn night_log_lists_its_exposures() {
    let d = tmpdir("night");
    let n = d.join("night.mcap");
    simulate_to(
        "night",
        &n,
        &[
            "--duration",
            "1",
            "--observations",
            "at-good,ut-vibrations",
            "--piezotf-duration",
            "8",
        ],
    );
    let i = run_json(&["--json", "info", n.to_str().unwrap()]);
    let ex = i["exposures"].as_array().unwrap();
    assert_eq!(
        ex.len(),
        16,
        "dark, 4 flats, 6 P2VM, WAVE, PIEZOTF, SKY, 2 observations"
    );
    let types: Vec<&str> = ex.iter().map(|e| e["dpr_type"].as_str().unwrap()).collect();
    assert_eq!(types[0], "DARK");
    assert_eq!(types.iter().filter(|t| **t == "FLAT").count(), 4);
    assert_eq!(types.iter().filter(|t| **t == "P2VM").count(), 6);
    assert_eq!(types.iter().filter(|t| **t == "OBJECT").count(), 2);
    assert_eq!(types.iter().filter(|t| **t == "WAVE").count(), 1);
    assert_eq!(types[12], "PIEZOTF");
    assert_eq!(ex[12]["frames"], 8 * 909, "--piezotf-duration 8");
    assert_eq!(types[13], "SKY", "the sky next to the observations");
    assert_eq!(&types[14..], ["OBJECT", "OBJECT"]);
    assert_eq!(ex[14]["frames"], 909);
    assert_eq!(ex[15]["frames"], 909);
    // Each observation its own preset: the second is on UTs.
    let log = gravity_ft::io::mcap::NightLog::open(&n).unwrap();
    let telescop = |k: usize| {
        log.exposures()[k]
            .header
            .string("TELESCOP")
            .map(str::to_string)
    };
    assert_eq!(telescop(14).as_deref(), Some("ESO-VLTI-A1234"));
    assert_eq!(telescop(15).as_deref(), Some("ESO-VLTI-U1234"));
    // Each exposure its own start, the night log's start_ns.
    let mut last = 0u64;
    for e in log.exposures() {
        let acq = e.header.string("ESO PCR ACQ START").unwrap();
        let t = gravity_ft::io::UtcTime::parse_iso(acq).unwrap();
        assert_eq!(t.ns() as u64, e.start_ns, "{acq}");
        assert_eq!(e.header.string("DATE-OBS"), Some(acq));
        assert!(e.start_ns > last);
        last = e.start_ns;
    }
    assert_eq!(
        log.exposures()[0].header.string("ESO PCR ACQ START"),
        Some("2026-12-14T00:00:00.000000")
    );

    // Replay of one exposure of the night log (`--exposure N`), as of a FITS exposure; an
    // exposure that is not there is a clear error that writes nothing.
    let r = root();
    let (p2vm, piezo) = (
        r.join("testdata/sim/p2vm.fits"),
        r.join("testdata/sim/piezo.fits"),
    );
    let out = d.join("replay14");
    let replay = |exposure: &str, out: &std::path::Path| {
        vec![
            "replay".to_string(),
            n.display().to_string(),
            "--exposure".into(),
            exposure.into(),
            "--p2vm".into(),
            p2vm.display().to_string(),
            "--piezo".into(),
            piezo.display().to_string(),
            "-o".into(),
            out.display().to_string(),
            "-q".into(),
        ]
    };
    let mut args = vec!["--json".to_string()];
    args.extend(replay("14", &out));
    let s = run_json(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(s["exposure"], 14);
    assert_eq!(num(&s, &["replay", "n_frames"]), 909.0);
    assert_eq!(num(&s, &["replay", "n_with_opdc"]), 909.0);
    assert_eq!(s["replay"]["pol_available"], Value::Bool(true));
    assert!(s["inputs"][0]["path"]
        .as_str()
        .unwrap()
        .ends_with("night.mcap"));
    for f in [
        "telemetry.parquet",
        "pol.parquet",
        "vis.oifits",
        "summary.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let missing = d.join("replay99");
    let args = replay("99", &missing);
    let o = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_clean_failure(&o, &["night.mcap", "99"]);
    assert!(!missing.exists());
    // A selection naming several is for `batch`; one naming one is that one.
    let args = replay("13-14", &missing);
    let o = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_clean_failure(&o, &["selects 2 exposures (13-14)", "gravity-ft batch"]);
    assert!(!missing.exists());
    let piezo_out = d.join("piezo-from-night.fits");
    let p = run_json(&[
        "--json",
        "identify-piezo",
        n.to_str().unwrap(),
        "--exposure",
        "type=PIEZOTF",
        "-o",
        piezo_out.to_str().unwrap(),
    ]);
    assert_eq!(p["dpr_type"], "PIEZOTF");

    // `extract`: the exposure as a FITS recording, its truth next to it; replayed, it gives
    // the night's exposure's figures exactly (the same frames and OPDC rows, in float ADU).
    let fits = d.join("obs14.fits");
    let e = run_json(&[
        "--json",
        "extract",
        n.to_str().unwrap(),
        "--exposure",
        "14",
        "-o",
        fits.to_str().unwrap(),
    ]);
    assert_eq!(e["exposures"][0]["frames"], 909);
    assert!(d.join("obs14.truth.fits").is_file());
    let out_fits = d.join("replay14-fits");
    let mut args = replay("14", &out_fits);
    args[1] = fits.display().to_string();
    args.drain(2..4);
    let mut j = vec!["--json".to_string()];
    j.extend(args);
    let f = run_json(&j.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(
        f["baselines"], s["baselines"],
        "the extracted exposure replays alike"
    );
    assert_eq!(f["replay"]["n_frames"], s["replay"]["n_frames"]);
    // Several exposures go to a directory, each named by its ARCFILE.
    let dir = d.join("p2vm-scans");
    let e = run_json(&[
        "--json",
        "extract",
        n.to_str().unwrap(),
        "--exposure",
        "type=P2VM",
        "-o",
        dir.to_str().unwrap(),
    ]);
    let written: Vec<&str> = e["exposures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["file"].as_str().unwrap())
        .collect();
    assert_eq!(written.len(), 6);
    let names: std::collections::BTreeSet<&str> = written
        .iter()
        .map(|w| {
            std::path::Path::new(w)
                .file_name()
                .unwrap()
                .to_str()
                .unwrap()
        })
        .collect();
    assert_eq!(names.len(), 6, "{written:?}");
    assert!(
        names
            .iter()
            .all(|n| n.starts_with("GRAVI.2026-12-1") && n.ends_with(".fits")),
        "{written:?}"
    );
    let o = run(&[
        "extract",
        n.to_str().unwrap(),
        "--exposure",
        "0-2",
        "-o",
        d.join("one.fits").to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["3 exposures selected", "directory"]);

    // `calibrate NIGHT.mcap` takes the night's calibrations by itself and says what it left
    // out; a selection narrows it (and then lacks roles, a clear error).
    let p = d.join("night-p2vm.fits");
    let c = run_json(&[
        "--json",
        "calibrate",
        n.to_str().unwrap(),
        "-o",
        p.to_str().unwrap(),
    ]);
    assert_eq!(
        c["files"].as_array().unwrap().len(),
        12,
        "DARK, FLAT ×4, P2VM ×6, WAVE"
    );
    let skipped: Vec<&str> = c["skipped"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k["file"].as_str().unwrap())
        .collect();
    assert_eq!(
        skipped.len(),
        4,
        "PIEZOTF, SKY and two observations: {skipped:?}"
    );
    assert!(
        skipped[0].ends_with("night.mcap exposure 12"),
        "{skipped:?}"
    );
    let o = run(&[
        "calibrate",
        n.to_str().unwrap(),
        "--exposure",
        "type=P2VM",
        "-o",
        d.join("x.fits").to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["missing DARK", "exposure 5 = P2VM pair 12"]);
    let o = run(&[
        "calibrate",
        n.to_str().unwrap(),
        "--exposure",
        "1-x",
        "-o",
        "x.fits",
    ]);
    assert_clean_failure(&o, &["not an exposure selection"]);
}

/// The shipped sample is what the documented command produces (testdata/README.md).
#[test]
fn shipped_sample_regenerates_identically() {
    let d = tmpdir("sample");
    let f = d.join("obs_at_good.fits");
    simulate_observation(
        &f,
        &[
            "--preset",
            "at-good",
            "--duration",
            "3",
            "--seed",
            "1",
            "--instrument-seed",
            "1",
        ],
    );
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for name in ["obs_at_good.fits", "obs_at_good.truth.fits"] {
        let shipped = std::fs::read(root.join("testdata/sim").join(name)).unwrap();
        let fresh = std::fs::read(d.join(name)).unwrap();
        assert!(
            shipped == fresh,
            "testdata/sim/{name} is stale: regenerate it with the command in testdata/README.md"
        );
    }
}

/// `calibrate` on a simulated calibration set (files in any order): the product is written,
/// the JSON summary reports the roles and the quality; a missing role and an existing product
/// are clean errors.
#[test]
fn calibrate_simulated_set_json_and_errors() {
    let d = tmpdir("calibrate");
    let mut files: Vec<String> = vec![];
    let mut sim = |name: &str, extra: &[&str]| {
        let f = d.join(format!("{name}.fits"));
        let mut args = vec!["simulate"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--duration", "1", "--instrument-seed", "3", "-q", "-o"]);
        args.push(f.to_str().unwrap());
        let o = run(&args);
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        files.push(f.to_str().unwrap().to_string());
    };
    for pair in ["34", "12", "13", "14", "23", "24"] {
        sim(&format!("p2vm{pair}"), &["p2vm", "--pair", pair]);
    }
    for beam in ["2", "1", "4", "3"] {
        sim(&format!("flat{beam}"), &["flat", "--beam", beam]);
    }
    sim("dark", &["dark"]);
    let out = d.join("p2vm.fits");
    let mut args: Vec<&str> = vec!["--json", "calibrate"];
    args.extend(files.iter().map(String::as_str));
    args.extend_from_slice(&["-o", out.to_str().unwrap()]);
    let v = run_json(&args);
    assert_eq!(v["files"].as_array().unwrap().len(), 11);
    assert_eq!(v["channels"].as_u64(), Some(6));
    assert!(num(&v, &["condition_number_max"]) < 5.0);
    let coh = num(&v, &["coherence_avg"]);
    assert!(coh > 0.85 && coh < 1.0, "{coh}");
    assert!(out.exists());
    // The product exists: no overwrite without --force.
    let o = run(&args);
    assert_clean_failure(&o, &["--force"]);
    // A missing flat.
    let without: Vec<&str> = args
        .iter()
        .copied()
        .filter(|a| !a.ends_with("flat3.fits"))
        .chain(["--force"])
        .collect();
    let o = run(&without);
    assert_clean_failure(&o, &["missing FLAT beam 3"]);
    // The help's own example is a glob over the folder: it takes the truth files that
    // `simulate` wrote next to each exposure too, which are left out with a note.
    let mut all: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().path().display().to_string())
        .filter(|p| p.ends_with(".fits") && !p.ends_with("p2vm.fits"))
        .collect();
    all.sort();
    assert_eq!(all.len(), 22);
    let mut args: Vec<&str> = vec!["--json", "calibrate"];
    args.extend(all.iter().map(String::as_str));
    args.extend_from_slice(&["-o", out.to_str().unwrap(), "--force"]);
    let v = run_json(&args);
    assert_eq!(v["files"].as_array().unwrap().len(), 11);
    let skipped = v["skipped"].as_array().unwrap();
    assert_eq!(skipped.len(), 11);
    assert!(skipped
        .iter()
        .all(|k| k["reason"] == "a simulator truth file"
            && k["file"].as_str().unwrap().ends_with(".truth.fits")));
    let _ = std::fs::remove_dir_all(&d);
}

/// `identify-piezo` on a simulated PIEZOTF (40 s, see tests/it/identify_piezo.rs for the noise
/// budget): each tap of Table "tb:gain" within 2 % of G_piezo, G_piezo within 1 %, the −90°
/// frequencies of Fig. "fig:bode" within 1 Hz; the product and both Bode PNGs are written and not
/// overwritten without --force.
#[test]
fn identify_piezo_recovers_table_gain() {
    const TAPS: [[f64; 5]; 4] = [
        [0.16, -0.15, 6.52, 9.61, 1.31],
        [-0.03, 0.09, 4.08, 9.01, 4.72],
        [-0.22, 0.11, 3.56, 7.12, 7.05],
        [-0.10, 0.12, 4.41, 11.14, 1.85],
    ];
    const F90: [f64; 4] = [61.5, 56.4, 53.9, 59.0];
    let d = tmpdir("identify-piezo");
    let rec = d.join("ptf.fits");
    simulate_to("piezotf", &rec, &["--duration", "40"]);
    let out = d.join("piezo.fits");
    let args = [
        "--json",
        "identify-piezo",
        rec.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ];
    let v = run_json(&args);
    assert_eq!(v["command"], "identify-piezo");
    assert_eq!(v["tap_unit"], "rad/V");
    // The telescopes of the input go with the product (replay compares them).
    let (ph, rh) = (
        gravity_ft::io::fits::read_primary_header(&out).unwrap(),
        gravity_ft::io::fits::read_primary_header(&rec).unwrap(),
    );
    for n in 1..=4 {
        let key = format!("ESO ISS CONF STATION{n}");
        assert!(
            rh.string(&key).is_some(),
            "{key} missing from the simulated input"
        );
        assert_eq!(ph.string(&key), rh.string(&key), "{key}");
    }
    let beams = v["beams"].as_array().unwrap();
    assert_eq!(beams.len(), 4);
    for (t, b) in beams.iter().enumerate() {
        assert_eq!(b["beam"].as_u64(), Some(t as u64 + 1));
        let g: f64 = TAPS[t].iter().sum();
        let taps: Vec<f64> = b["taps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!(taps.len(), 5);
        for k in 0..5 {
            assert!(
                (taps[k] - TAPS[t][k]).abs() < 0.02 * g,
                "beam {} tap {}: {}",
                t + 1,
                k + 1,
                taps[k]
            );
        }
        assert!(rel(num(b, &["gain"]), g) < 0.01, "beam {}: {b}", t + 1);
        assert!((num(b, &["f_minus90_hz"]) - F90[t]).abs() < 1.0, "{b}");
        let delay = num(b, &["delay_dit"]);
        assert!((3.5..4.5).contains(&delay), "{delay}");
        let r = num(b, &["residual_rms_rad"]);
        assert!(r > 0.0 && r < 0.2, "{r}");
        assert_eq!(b["header_taps"].as_array().unwrap().len(), 5);
    }
    assert!(out.exists());
    assert!(d.join("piezo.png").exists());
    assert!(d.join("piezo_gain.png").exists());
    let o = run(&args);
    assert_clean_failure(&o, &["--force"]);
    let _ = std::fs::remove_dir_all(&d);
}

/// `identify-piezo --from-pixels --p2vm`: phases from a P2VM calibrated on simulated files give
/// the same taps; and bad input fails cleanly with nothing written.
#[test]
fn identify_piezo_from_pixels_and_bad_input() {
    let d = tmpdir("identify-piezo-bad");
    let sim = |name: &str, extra: &[&str], dur: &str| -> String {
        let f = d.join(format!("{name}.fits"));
        let mut args = vec!["simulate"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--duration", dur, "-q", "-o"]);
        args.push(f.to_str().unwrap());
        let o = run(&args);
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        f.to_str().unwrap().to_string()
    };
    let ptf = sim("ptf", &["piezotf"], "8");
    let mut cal = vec![];
    for pair in ["12", "13", "14", "23", "24", "34"] {
        cal.push(sim(&format!("p2vm{pair}"), &["p2vm", "--pair", pair], "1"));
    }
    for beam in ["1", "2", "3", "4"] {
        cal.push(sim(&format!("flat{beam}"), &["flat", "--beam", beam], "1"));
    }
    let dark = sim("dark", &["dark"], "1");
    cal.push(dark.clone());
    let p2vm = d.join("p2vm.fits");
    let mut args: Vec<&str> = vec!["calibrate"];
    args.extend(cal.iter().map(String::as_str));
    args.extend_from_slice(&["-o", p2vm.to_str().unwrap()]);
    let o = run(&args);
    assert!(o.status.success(), "{}", stderr(&o));

    let a = d.join("a.fits");
    let b = d.join("b.fits");
    let va = run_json(&[
        "--json",
        "identify-piezo",
        &ptf,
        "-o",
        a.to_str().unwrap(),
        "--no-plot",
    ]);
    let vb = run_json(&[
        "--json",
        "identify-piezo",
        &ptf,
        "--from-pixels",
        "--p2vm",
        p2vm.to_str().unwrap(),
        "-o",
        b.to_str().unwrap(),
        "--no-plot",
    ]);
    assert!(vb["phase_source"].as_str().unwrap().starts_with("pixels"));
    for t in 0..4 {
        let ga = num(&va["beams"][t], &["gain"]);
        let gb = num(&vb["beams"][t], &["gain"]);
        // The calibrated P2VM differs slightly from the true V2PM: same gains to 0.5 %.
        assert!(rel(gb, ga) < 0.005, "beam {}: {gb} vs {ga}", t + 1);
        let fb = num(&vb["beams"][t], &["f_minus90_hz"]);
        assert!((fb - [61.5, 56.4, 53.9, 59.0][t]).abs() < 1.0, "{fb}");
    }

    let out = d.join("bad.fits");
    let out_s = out.to_str().unwrap();
    // Wrong DPR TYPE.
    let r = run(&["identify-piezo", &dark, "-o", out_s]);
    assert_clean_failure(&r, &["DARK", "PIEZOTF or VLTITF"]);
    // Too short.
    let short = sim("short", &["piezotf"], "0.2");
    let r = run(&["identify-piezo", &short, "-o", out_s]);
    assert_clean_failure(&r, &["too short"]);
    // Bad parameters.
    let r = run(&["identify-piezo", &ptf, "-o", out_s, "--highpass", "200"]);
    assert_clean_failure(&r, &["odd"]);
    let r = run(&["identify-piezo", &ptf, "-o", out_s, "--from-pixels"]);
    assert_clean_failure(&r, &["--p2vm"]);
    let r = run(&[
        "identify-piezo",
        &ptf,
        "-o",
        out_s,
        "--from-pixels",
        "--p2vm",
        &dark,
    ]);
    assert_clean_failure(&r, &["P2VM"]);
    let r = run(&["identify-piezo", "no-such.fits", "-o", out_s]);
    assert_clean_failure(&r, &["no-such.fits"]);
    assert!(!out.exists(), "nothing written on error");
    assert!(!d.join("bad.png").exists());
    let _ = std::fs::remove_dir_all(&d);
}

// ---------------------------------------------------------------------------------------------
// replay (the main job) on the shipped sample
// ---------------------------------------------------------------------------------------------

fn root() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// PNG width and height from the IHDR chunk (bytes 16..24), after checking the signature.
fn png_size(path: &std::path::Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(b.len() > 1000, "{} is nearly empty", path.display());
    assert_eq!(
        &b[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        path.display()
    );
    assert_eq!(&b[12..16], b"IHDR");
    let w = u32::from_be_bytes(b[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(b[20..24].try_into().unwrap());
    (w, h)
}

/// `replay REC -o OUT` with the shipped sample's P2VM and piezo model, then `extra`.
fn replay_args(rec: &std::path::Path, out: &std::path::Path, extra: &[&str]) -> Vec<String> {
    let r = root();
    let text = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let mut args = vec![
        "replay".to_string(),
        text(rec),
        "--p2vm".into(),
        text(&r.join("testdata/sim/p2vm.fits")),
        "--piezo".into(),
        text(&r.join("testdata/sim/piezo.fits")),
        "-o".into(),
        text(out),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

fn run_strings(args: &[String]) -> Output {
    run(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// [`replay_args`] with `--json` and `-q`, checked to succeed: the summary.
fn replay_json(rec: &std::path::Path, out: &std::path::Path, extra: &[&str]) -> Value {
    let mut args = vec!["--json".to_string()];
    args.extend(replay_args(rec, out, &[&["-q"], extra].concat()));
    run_json(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn replay_sample(out: &std::path::Path, extra: &[&str]) -> Value {
    replay_json(&root().join("testdata/sim/obs_at_good.fits"), out, extra)
}

/// `simulate SCENARIO -o PATH` with `flags`, checked to succeed.
fn simulate_to(scenario: &str, path: &std::path::Path, flags: &[&str]) {
    let mut args = vec!["simulate", scenario, "-q", "-o", path.to_str().unwrap()];
    args.extend_from_slice(flags);
    let o = run(&args);
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
}

fn simulate_observation(path: &std::path::Path, flags: &[&str]) {
    simulate_to("observation", path, flags);
}

/// The README's first command: replay of the shipped observation with its P2VM and piezo model.
/// Every product is there, readable by the independent readers, and the numbers are those of
/// an at-good observation (DESIGN.md §8: 75–150 nm).
#[test]
fn replay_of_the_shipped_sample_writes_every_product() {
    let dir = tmpdir("replay");
    let out = dir.join("out");
    let s = replay_sample(&out, &[]);
    assert_eq!(num(&s, &["replay", "n_frames"]), 2727.0);
    assert_eq!(num(&s, &["replay", "n_with_opdc"]), 2727.0);
    assert_eq!(s["replay"]["pol_available"], Value::Bool(true));
    let baselines = s["baselines"].as_array().unwrap();
    assert_eq!(baselines.len(), 6);
    for b in baselines {
        let rms = b["residual_rms_nm_noise_subtracted"].as_f64().unwrap();
        assert!((50.0..200.0).contains(&rms), "{b}");
        assert!(b["tracking_ratio"].as_f64().unwrap() > 0.95, "{b}");
        assert!(b["median_snr"].as_f64().unwrap() > 10.0, "{b}");
    }
    for f in [
        "telemetry.parquet",
        "pol.parquet",
        "psd.parquet",
        "residuals.parquet",
        "residuals.csv",
        "baselines.parquet",
        "baselines.csv",
        "vis.oifits",
        "summary.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert_eq!(png_size(&out.join("plots/psd.png")), (1200, 1300));
    assert_eq!(png_size(&out.join("plots/timeseries.png")), (1200, 2000));
    assert_eq!(png_size(&out.join("plots/residual_vs_snr.png")), (900, 700));
    // summary.json on disk is what --json printed.
    let disk: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(disk, s);
    // Inputs with their BLAKE3 (checked against the Python package in check_replay.py).
    assert_eq!(s["inputs"].as_array().unwrap().len(), 3);
    assert_eq!(s["inputs"][0]["blake3"].as_str().unwrap().len(), 64);
    assert!(s["inputs"][0].get("sha256").is_none());
    // No staging directory left behind.
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // An existing OUTDIR is not overwritten without --force.
    let o = run(&[
        "replay",
        root()
            .join("testdata/sim/obs_at_good.fits")
            .to_str()
            .unwrap(),
        "--p2vm",
        root().join("testdata/sim/p2vm.fits").to_str().unwrap(),
        "--piezo",
        root().join("testdata/sim/piezo.fits").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["exists", "--force"]);

    // The independent readers (pyarrow, polars, scipy, astropy).
    match std::env::var_os("GRAVITY_FT_PYTHON") {
        Some(py) => {
            let o = Command::new(py)
                .arg(root().join("tests/python/check_replay.py"))
                .arg(&out)
                .output()
                .unwrap();
            assert!(
                o.status.success() && String::from_utf8_lossy(&o.stdout).contains("OK"),
                "check_replay.py: {}{}",
                String::from_utf8_lossy(&o.stdout),
                stderr(&o)
            );
        }
        None if std::env::var_os("CI").is_some() => panic!("CI must set GRAVITY_FT_PYTHON"),
        None => eprintln!("skipped the Python checks: GRAVITY_FT_PYTHON unset"),
    }
}

/// The columns `names` of a CSV product, parsed as numbers (`NaN` as NaN).
fn csv_columns(path: &std::path::Path, names: &[String]) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let idx: Vec<usize> = names
        .iter()
        .map(|n| {
            header
                .iter()
                .position(|h| h.trim_matches('"') == n)
                .unwrap_or_else(|| panic!("{}: no column {n}", path.display()))
        })
        .collect();
    let mut cols = vec![vec![]; names.len()];
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        for (c, &i) in idx.iter().enumerate() {
            cols[c].push(f[i].trim_matches('"').parse::<f64>().unwrap_or(f64::NAN));
        }
    }
    cols
}

/// The shipped sample replayed as the README does (calibrated P2VM, identified piezo, cold
/// start) keeps, within 5 % per baseline, the figures it had before the recorded loop's set
/// point and the POL's order check (issue 14; measured with the version before them, commit
/// 427dc55): the POL against the truth atmosphere (RMS about its constant fringe offset, nm,
/// over the DITs with a POL, none of them a fringe off) and the residual table's
/// noise-subtracted exposure RMS (nm).
#[test]
fn replay_of_the_shipped_sample_keeps_its_figures() {
    const POL_VS_TRUTH_NM: [f64; 6] = [17.34, 18.40, 17.62, 18.82, 18.08, 18.97];
    const RESIDUAL_NM: [f64; 6] = [140.28, 152.50, 138.17, 147.11, 149.47, 140.57];
    let dir = tmpdir("replay-figures").join("out");
    let s = replay_sample(&dir, &["--format", "csv", "--no-plots"]);
    let names: Vec<String> = ["12", "13", "14", "23", "24", "34"]
        .iter()
        .map(|b| format!("pol_{b}"))
        .collect();
    let pol = csv_columns(&dir.join("pol.csv"), &names);
    let truth = gravity_ft::io::fits::read_table(
        &root().join("testdata/sim/obs_at_good.truth.fits"),
        "TRUTH_DIT",
    )
    .unwrap();
    let Some(gravity_ft::io::fits::ColumnData::F64 { values: atm, .. }) =
        truth.column("ATM_PISTON").map(|c| &c.data)
    else {
        panic!("TRUTH_DIT has no ATM_PISTON in double precision");
    };
    let pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];
    for (b, &(i, j)) in pairs.iter().enumerate() {
        let d: Vec<f64> = (0..pol[b].len())
            .filter(|&n| pol[b][n].is_finite())
            .map(|n| pol[b][n] - (atm[4 * n + j] - atm[4 * n + i]))
            .collect();
        assert!(d.len() > 2600, "baseline {b}: POL on {} DITs", d.len());
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let fringes = mean / 2.2;
        assert!(
            (fringes - fringes.round()).abs() < 0.05,
            "offset {fringes} fringes"
        );
        let worst = d.iter().map(|x| (x - mean).abs()).fold(0.0, f64::max);
        assert!(worst < 1.1, "baseline {b}: a DIT {worst} µm off (a fringe)");
        let rms_nm =
            1e3 * (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
        assert!(
            rel(rms_nm, POL_VS_TRUTH_NM[b]) < 0.05,
            "baseline {b}: POL − truth {rms_nm:.2} nm, before {:.2}",
            POL_VS_TRUTH_NM[b]
        );
        let res = num(&s["baselines"][b], &["residual_rms_nm_noise_subtracted"]);
        assert!(
            rel(res, RESIDUAL_NM[b]) < 0.05,
            "baseline {b}: residual {res:.2} nm, before {:.2}",
            RESIDUAL_NM[b]
        );
        assert_eq!(s["baselines"][b]["set_point"], "STEPS");
    }
}

/// Every file under `dir`, relative, sorted.
fn tree(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    common::files(dir)
}

/// `--tables minimal` (issue #17): no telemetry table, every other product byte for byte a
/// full replay's (vis.oifits but for its DATE card, summary.json but for its products list,
/// which says what was written).
#[test]
fn replay_tables_minimal_leaves_out_only_the_telemetry() {
    let dir = tmpdir("replay-tables");
    let full = replay_sample(&dir.join("full"), &[]);
    let minimal = replay_sample(&dir.join("minimal"), &["--tables", "minimal"]);
    let (a, b) = (tree(&dir.join("full")), tree(&dir.join("minimal")));
    let telemetry = std::path::PathBuf::from("telemetry.parquet");
    assert!(a.contains(&telemetry), "{a:?}");
    assert!(!b.contains(&telemetry), "{b:?}");
    let rest: Vec<_> = a.iter().filter(|f| **f != telemetry).cloned().collect();
    assert_eq!(rest, b);
    for f in &b {
        let (x, y) = (
            std::fs::read(dir.join("full").join(f)).unwrap(),
            std::fs::read(dir.join("minimal").join(f)).unwrap(),
        );
        match f.to_str().unwrap() {
            "summary.json" => {}
            // The command line differs (`--tables minimal`, OUTDIR): provenance only, and the
            // recorded value of the `tables` parameter.
            "vis.oifits" => {
                let tables_value = |card: &str| {
                    card.starts_with("HIERARCH ESO PRO REC1 PARAM")
                        && (card.contains("VALUE = 'full") || card.contains("VALUE = 'minimal"))
                };
                let (x, y) = (
                    common::fits_without_provenance_and(&x, &tables_value),
                    common::fits_without_provenance_and(&y, &tables_value),
                );
                assert!(x == y, "{f:?} differs");
                let n = |b: &[u8]| {
                    b.chunks(80)
                        .filter(|c| {
                            String::from_utf8_lossy(c).starts_with("HIERARCH ESO PRO REC1 PARAM")
                        })
                        .count()
                };
                assert!(n(&x) >= 13, "the other parameters are compared");
            }
            _ => assert!(x == y, "{f:?} differs"),
        }
    }
    let products = |s: &Value| -> Vec<String> {
        s["products"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p.as_str().unwrap().to_string())
            .collect()
    };
    let mut expected = products(&full);
    expected.retain(|p| p != "telemetry.parquet");
    assert_eq!(products(&minimal), expected);
    assert!(products(&full).contains(&"telemetry.parquet".to_string()));
    // Beyond the products list, only the provenance differs (the command line, when).
    let strip = |s: &Value| {
        let mut s = s.clone();
        let o = s.as_object_mut().unwrap();
        for k in ["products", "command_line", "started", "host"] {
            o.remove(k);
        }
        s
    };
    assert_eq!(strip(&full), strip(&minimal));
    // CSV tables likewise.
    let m = replay_sample(
        &dir.join("csv"),
        &["--tables", "minimal", "--format", "csv"],
    );
    assert!(!dir.join("csv/telemetry.csv").exists());
    assert!(dir.join("csv/pol.csv").is_file());
    assert!(!m["products"].to_string().contains("telemetry"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Faint data (issue #17): the POL PSD is NaN on every baseline (each segment holds a DIT
/// without POL) but some residual spectra exist; `psd.png` is still drawn, with the residual.
#[test]
fn replay_of_faint_data_draws_the_residual_psd() {
    let dir = tmpdir("replay-faint");
    let rec = dir.join("faint.fits");
    simulate_observation(&rec, &["--preset", "faint"]);
    let s = replay_json(&rec, &dir.join("out"), &[]);
    let psd = &s["psd"];
    // The case of the issue: no POL spectrum at all.
    assert_eq!(
        psd["pol_segments"],
        serde_json::json!([0, 0, 0, 0, 0, 0]),
        "{psd}"
    );
    assert!(
        psd["residual_segments"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n.as_u64().unwrap() > 0),
        "{psd}"
    );
    assert!(
        s["products"].to_string().contains("plots/psd.png"),
        "{}",
        s["products"]
    );
    assert_eq!(png_size(&dir.join("out/plots/psd.png")), (1200, 1300));
    assert_eq!(
        png_size(&dir.join("out/plots/timeseries.png")),
        (1200, 2000)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--format csv` writes the per-DIT tables as CSV, with the same values as Parquet's summary;
/// `--checksum sha256` gives the inputs' SHA-256 instead of their BLAKE3.
#[test]
fn replay_csv_format() {
    let dir = tmpdir("replay-csv");
    let out = dir.join("out");
    let s = replay_sample(
        &out,
        &["--format", "csv", "--no-plots", "--checksum", "sha256"],
    );
    // --checksum sha256: what coreutils' sha256sum says of each input.
    for f in s["inputs"].as_array().unwrap() {
        let o = Command::new("sha256sum")
            .arg(f["path"].as_str().unwrap())
            .output()
            .unwrap();
        let want = String::from_utf8_lossy(&o.stdout);
        assert_eq!(f["sha256"].as_str(), want.split_whitespace().next(), "{f}");
        assert!(f.get("blake3").is_none());
    }
    for f in [
        "telemetry.csv",
        "pol.csv",
        "psd.csv",
        "residuals.csv",
        "residuals.parquet",
        "baselines.csv",
        "baselines.parquet",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert!(!out.join("pol.parquet").exists());
    let text = std::fs::read_to_string(out.join("pol.csv")).unwrap();
    let header = text.lines().next().unwrap();
    assert!(header.starts_with("time,pol_12,pol_13"), "{header}");
    assert_eq!(text.lines().count(), 2728);
    assert!(s["baselines"][0]["residual_rms_nm"].as_f64().unwrap() > 0.0);
}

/// `--nperseg`: the spectra of `psd.parquet` use segments of that length (one-sided: n/2 + 1
/// frequencies spaced by rate/n), and the summary says which.
#[test]
fn replay_nperseg_sets_the_welch_segments() {
    let dir = tmpdir("replay-nperseg");
    let out = dir.join("out");
    let s = replay_sample(&out, &["--format", "csv", "--no-plots", "--nperseg", "512"]);
    assert_eq!(s["psd"]["nperseg"], 512);
    assert_eq!(s["psd"]["nperseg_requested"], 512);
    let text = std::fs::read_to_string(out.join("psd.csv")).unwrap();
    let rows: Vec<&str> = text.lines().skip(1).collect();
    assert_eq!(rows.len(), 257);
    let f1: f64 = rows[1].split(',').next().unwrap().parse().unwrap();
    let rate = num(&s, &["config", "rate_hz"]);
    assert!(
        rel(f1, rate / 512.0) < 1e-12,
        "{f1} Hz vs {} Hz",
        rate / 512.0
    );
    // The default: 4096, shortened to the DITs of the 2727-DIT sample from the first complete
    // POL on: that needs five recorded commands in the piezo history and a valid group delay to
    // set the fringe order (the 40-DIT average, DESIGN.md §4.4).
    let d = replay_sample(&dir.join("default"), &["--no-plots"]);
    assert_eq!(d["psd"]["nperseg_requested"], 4096);
    let first = d["psd"]["first_dit"].as_u64().unwrap();
    assert!(
        (40..=60).contains(&first),
        "first complete POL at DIT {first}"
    );
    assert_eq!(d["psd"]["nperseg"].as_u64(), Some(2727 - first));
}

/// `--initial-state` with the truth file also as `--p2vm` (the simulator's own V2PM and
/// background): the shipped sample replayed from the snapshot at its first frame reproduces
/// the simulator's double-precision commands to 1e-9 rad and its states exactly. With the
/// calibrated P2VM instead the estimates, and so the commands, differ (the calibration is not
/// the truth), and a cold start differs too.
#[test]
fn replay_from_the_truth_snapshot_reproduces_the_recorded_loop() {
    let dir = tmpdir("replay-initial-state");
    let r = root();
    let truth = r.join("testdata/sim/obs_at_good.truth.fits");
    let s = run_json(&[
        "--json",
        "replay",
        r.join("testdata/sim/obs_at_good.fits").to_str().unwrap(),
        "--p2vm",
        truth.to_str().unwrap(),
        "--piezo",
        r.join("testdata/sim/piezo.fits").to_str().unwrap(),
        "--initial-state",
        truth.to_str().unwrap(),
        "--no-plots",
        "-q",
        "-o",
        dir.join("exact").to_str().unwrap(),
    ]);
    let rr = &s["replay"];
    assert!(num(rr, &["max_command_diff_sim_rad"]) < 1e-9, "{rr}");
    assert!(
        !s["notes"].to_string().contains("this recording's truth"),
        "{}",
        s["notes"]
    );
    assert!(num(rr, &["max_dl_diff_m"]) < 1e-12, "{rr}");
    assert_eq!(rr["state_mismatches"], 0, "{rr}");
    assert!(s["pd_model"].as_str().unwrap().contains("simulator"));
    let calibrated = replay_sample(
        &dir.join("calibrated"),
        &["--no-plots", "--initial-state", truth.to_str().unwrap()],
    );
    assert!(num(&calibrated["replay"], &["max_command_diff_sim_rad"]) > 1e-3);
    let cold = replay_sample(&dir.join("cold"), &["--no-plots"]);
    assert!(num(&cold["replay"], &["max_command_diff_sim_rad"]) > 1e-3);

    // The text says why a cold start's commands differ, and only then.
    let sample = r.join("testdata/sim/obs_at_good.fits");
    let hint = "the core started from rest";
    let o = run_strings(&replay_args(
        &sample,
        &dir.join("cold-text"),
        &["--no-plots", "-q"],
    ));
    assert!(
        o.status.success() && stderr(&o).contains(hint),
        "{}",
        stderr(&o)
    );
    let o = run_strings(&replay_args(
        &sample,
        &dir.join("exact-text"),
        &[
            "--no-plots",
            "-q",
            "--initial-state",
            truth.to_str().unwrap(),
        ],
    ));
    assert!(
        o.status.success() && !stderr(&o).contains(hint),
        "{}",
        stderr(&o)
    );

    // Another recording's truth: of another seed, the commands part and a note asks; of
    // another rate, an error names both rates.
    for (name, flags) in [
        ("seed2", &["--seed", "2", "--duration", "1"][..]),
        ("r303", &["--rate", "303", "--duration", "1"][..]),
    ] {
        let other = dir.join(format!("{name}.fits"));
        let mut f = vec!["--preset", "at-good"];
        f.extend_from_slice(flags);
        simulate_observation(&other, &f);
        let other_truth = dir.join(format!("{name}.truth.fits"));
        let t = other_truth.to_str().unwrap();
        let args = ["--no-plots", "-q", "--initial-state", t];
        let out = dir.join(format!("with-{name}"));
        let mut a = replay_args(&sample, &out, &args);
        a[3] = t.into(); // --p2vm: the truth's own instrument
        let o = run_strings(&a);
        if name == "r303" {
            assert_clean_failure(&o, &["303 Hz", "909 Hz", "not this recording's truth"]);
        } else {
            assert!(o.status.success(), "{}", stderr(&o));
            assert!(
                stderr(&o).contains("is it this recording's truth?"),
                "{}",
                stderr(&o)
            );
        }
    }
}

/// Bad input: a P2VM of another detector layout, a piezo product that is not one, a missing
/// recording — clear errors naming the file, nothing written.
#[test]
fn replay_bad_input() {
    let dir = tmpdir("replay-bad");
    let r = root();
    let rec = r.join("testdata/sim/obs_at_good.fits");
    let piezo = r.join("testdata/sim/piezo.fits");
    // The ESO P2VM has 5 channels and the ESO region order: it does not fit the sample.
    let eso = r.join("testdata/eso/gravi_p2vm_map.fits");
    let out = dir.join("o1");
    let o = run(&[
        "replay",
        rec.to_str().unwrap(),
        "--p2vm",
        eso.to_str().unwrap(),
        "--piezo",
        piezo.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["gravi_p2vm_map.fits"]);
    assert!(!out.exists());
    // A P2VM given as piezo model.
    let o = run(&[
        "replay",
        rec.to_str().unwrap(),
        "--p2vm",
        r.join("testdata/sim/p2vm.fits").to_str().unwrap(),
        "--piezo",
        r.join("testdata/sim/p2vm.fits").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["PIEZO_FIT"]);
    assert!(!out.exists());
    let o = run(&[
        "replay",
        dir.join("nothing.fits").to_str().unwrap(),
        "--p2vm",
        r.join("testdata/sim/p2vm.fits").to_str().unwrap(),
        "--piezo",
        piezo.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["nothing.fits"]);
    assert!(!out.exists());
    // A P2VM product given as the recording; --exposure on a FITS file (one exposure); a Welch
    // segment too short for a spectrum.
    let sample = |extra: &[&str], recording: &std::path::Path| {
        let mut args = replay_args(recording, &out, extra);
        args.push("-q".into());
        run_strings(&args)
    };
    let p2vm = r.join("testdata/sim/p2vm.fits");
    assert_clean_failure(
        &sample(&[], &p2vm),
        &["p2vm.fits", "ESO PRO CATG", "not a recording"],
    );
    assert_clean_failure(
        &sample(&["--exposure", "3"], &rec),
        &["obs_at_good.fits", "--exposure 3", "night logs"],
    );
    assert_clean_failure(&sample(&["--nperseg", "8"], &rec), &["--nperseg", "16"]);
    assert!(!out.exists());
    let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
    assert!(left.is_empty(), "{left:?}");
}

/// A P2VM of another detector layout than the recording's — other channel count, polarization
/// mode or pixels per output (simulated recordings with `--nwave 5`, `--split`, `--nx 2`
/// against the sample's 6-channel combined nx = 1 P2VM) — is refused before anything is
/// written, naming the recording, the P2VM and what differs.
#[test]
fn replay_refuses_a_p2vm_of_another_layout() {
    let dir = tmpdir("replay-layout");
    for (flags, says) in [
        (&["--nwave", "5"][..], "5 spectral channels, the P2VM has 6"),
        (&["--split"][..], "polarization Split, the P2VM is Combined"),
        (&["--nx", "2"][..], "2 pixels per output, the P2VM/dark 1"),
    ] {
        let rec = dir.join(format!("rec{}.fits", flags.join("")));
        simulate_observation(&rec, &[&["--duration", "0.2"], flags].concat());
        let out = dir.join("out");
        let o = run_strings(&replay_args(&rec, &out, &[]));
        assert_clean_failure(&o, &[rec.to_str().unwrap(), "p2vm.fits", says]);
        assert!(!out.exists(), "{flags:?}: {} written", out.display());
    }
}

/// The piezo taps are per DIT: the sample's model, identified at 909 Hz, is refused for a
/// recording at 303 Hz, before anything is written.
#[test]
fn replay_refuses_a_piezo_model_of_another_rate() {
    let dir = tmpdir("replay-piezo-rate");
    let rec = dir.join("obs303.fits");
    simulate_observation(&rec, &["--rate", "303", "--duration", "0.5"]);
    let out = dir.join("out");
    let o = run_strings(&replay_args(&rec, &out, &[]));
    assert_clean_failure(
        &o,
        &["piezo.fits", "identified at 909 Hz", "runs at 303 Hz"],
    );
    assert!(!out.exists());
}

/// Saturation (DESIGN.md §10): a recording stored as 16-bit integers clips at 32767 ADU, and
/// replay excludes the pixels there by default — as many frames have excluded pixels as the
/// file has frames with a pixel at the ceiling (counted here from the pixels themselves), and
/// the summary says so. With the test switched off in the configuration, none are excluded.
#[test]
fn replay_excludes_the_pixels_an_integer_recording_clips() {
    let dir = tmpdir("replay-saturation");
    let rec = dir.join("bright.fits");
    // 72 000 photons per telescope and DIT put the brightest outputs at the 16-bit ceiling on
    // some frames only.
    simulate_observation(
        &rec,
        &["--integer-pixels", "--photons", "72000", "--duration", "1"],
    );
    let clipped = {
        use gravity_ft::io::{fits::FitsRecording, FrameBlock, Recording};
        let mut f = FitsRecording::open(&rec).unwrap();
        let npix = f.layout().npix();
        let mut block = FrameBlock::default();
        f.read_frames(0, f.n_frames(), &mut block).unwrap();
        (0..block.len())
            .filter(|&i| block.frame(i, npix).iter().any(|&p| p >= 32767.0))
            .count()
    };
    assert!(
        clipped > 10 && clipped < 900,
        "{clipped} frames at the ceiling"
    );
    let replay = |out: &str, extra: &[&str]| {
        replay_json(&rec, &dir.join(out), &[&["--no-plots"], extra].concat())
    };
    let s = replay("default", &[]);
    assert_eq!(
        s["replay"]["frames_with_excluded_pixels"].as_u64(),
        Some(clipped as u64)
    );
    let notes = s["notes"].to_string();
    assert!(notes.contains("32767 ADU"), "{notes}");
    let cfg = dir.join("no-saturation.toml");
    std::fs::write(&cfg, "[pixels]\nsaturation_adu = 1e9\n").unwrap();
    let s = replay("off", &["--config", cfg.to_str().unwrap()]);
    assert_eq!(s["replay"]["frames_with_excluded_pixels"].as_u64(), Some(0));
    assert!(!s["notes"].to_string().contains("saturated"));
}

/// A copy of the shipped sample with its OPDC table changed by `change`.
fn sample_with_opdc(
    dir: &std::path::Path,
    name: &str,
    change: fn(&mut gravity_ft::io::Opdc),
) -> std::path::PathBuf {
    sample_changed(dir, name, |_, _| {}, change)
}

/// A copy of the shipped sample with its frames and OPDC table changed.
fn sample_changed(
    dir: &std::path::Path,
    name: &str,
    change_frames: fn(&mut gravity_ft::io::FrameBlock, &gravity_ft::io::Layout),
    change: fn(&mut gravity_ft::io::Opdc),
) -> std::path::PathBuf {
    use gravity_ft::io::fits::{FitsRecording, FitsWriter, PixelType};
    use gravity_ft::io::{FrameBlock, Recording};
    let mut rec = FitsRecording::open(&root().join("testdata/sim/obs_at_good.fits")).unwrap();
    let mut block = FrameBlock::default();
    rec.read_frames(0, rec.n_frames(), &mut block).unwrap();
    change_frames(&mut block, rec.layout());
    let mut opdc = rec.opdc().unwrap().unwrap();
    change(&mut opdc);
    let path = dir.join(name);
    let mut w =
        FitsWriter::create(&path, rec.header(), rec.layout(), PixelType::F32, false).unwrap();
    w.write_frames(&block).unwrap();
    w.finish(Some(&opdc), &[]).unwrap();
    path
}

/// `STEPS` that says nothing usable on part of the exposure (issue 14, bad input): three rows
/// alone with a word that is none of the four patterns (they keep their neighbours' pattern),
/// 100 such rows in a row, 100 rows whose pattern changes every DIT. Those 200 DITs follow the
/// DIT rule, counted and said in a note; the windows say which set point they
/// used (the exposure's is "mixed", a frame inside the bad rows "DIT rule", one away from them
/// "STEPS"), and the residual of the exposure stays within 10 % of the clean sample's. Without a
/// `STEPS` column at all, every window is on the DIT rule, with a note.
#[test]
fn replay_with_steps_that_say_nothing_usable() {
    let dir = tmpdir("replay-bad-steps");
    let clean = replay_sample(&dir.join("clean"), &["--no-plots"]);
    let rec = sample_with_opdc(&dir, "bad-steps.fits", |o| {
        let steps = o.steps.as_mut().unwrap();
        for r in [500, 700, 900] {
            steps[r] = 0x0000_0001; // alone: keeps its neighbours' pattern
        }
        for v in &mut steps[1000..1100] {
            *v = 0x0000_0001; // π/8 on beam 1 alone: no pattern of Eq. "eq:seq"
        }
        let patterns: Vec<i32> = gravity_ft::rt::gd::MODULATION_PATTERNS
            .iter()
            .map(gravity_ft::io::recording::encode_steps)
            .collect();
        for (k, v) in steps[2000..2100].iter_mut().enumerate() {
            *v = patterns[k % 4];
        }
    });
    let out = dir.join("bad");
    let s = replay_json(&rec, &out, &["--no-plots", "--format", "csv"]);
    let sp = &s["replay"]["set_point"];
    assert_eq!(sp["steps_invalid"], 100, "{sp}");
    assert_eq!(sp["steps_inherited"], 3, "{sp}");
    assert!(sp["steps_flicker"].as_u64().unwrap() >= 98, "{sp}");
    assert_eq!(
        sp["dits_dit_rule"].as_u64().unwrap(),
        sp["steps_invalid"].as_u64().unwrap() + sp["steps_flicker"].as_u64().unwrap(),
        "{sp}"
    );
    let notes = s["notes"].to_string();
    assert!(
        notes.contains("on the DIT rule instead of the recorded STEPS"),
        "{notes}"
    );
    let table = std::fs::read_to_string(out.join("residuals.csv")).unwrap();
    let header: Vec<&str> = table.lines().next().unwrap().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| h.trim_matches('"') == name)
            .unwrap()
    };
    let (scope, set_point) = (col("scope"), col("set_point"));
    let (t0, t1) = (col("t_start_s"), col("t_end_s"));
    let rows: Vec<Vec<String>> = table
        .lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .map(|f| f.trim_matches('"').to_string())
                .collect()
        })
        .collect();
    let time0 = 1.0; // the sample's first DIT, s
    let at = |t: f64| {
        rows.iter()
            .find(|r| {
                let (a, b): (f64, f64) = (r[t0].parse().unwrap(), r[t1].parse().unwrap());
                r[scope] != "exposure" && a <= t && t < b
            })
            .unwrap_or_else(|| panic!("no frame at {t} s"))
    };
    assert_eq!(at(time0 + 1050.0 / 909.0)[set_point], "DIT rule");
    assert_eq!(at(time0 + 200.0 / 909.0)[set_point], "STEPS");
    for r in rows.iter().filter(|r| r[scope] == "exposure") {
        assert_eq!(r[set_point], "mixed");
    }
    assert_eq!(s["residual_set_point"], "mixed");
    for b in 0..6 {
        let (x, c) = (
            num(&s["baselines"][b], &["residual_rms_nm_noise_subtracted"]),
            num(
                &clean["baselines"][b],
                &["residual_rms_nm_noise_subtracted"],
            ),
        );
        assert!(rel(x, c) < 0.10, "baseline {b}: {x:.1} nm, clean {c:.1} nm");
    }

    let rec = sample_with_opdc(&dir, "no-steps.fits", |o| o.steps = None);
    let s = replay_json(&rec, &dir.join("none"), &["--no-plots"]);
    assert!(s["notes"]
        .to_string()
        .contains("no STEPS in the OPDC table"));
    for b in 0..6 {
        assert_eq!(s["baselines"][b]["set_point"], "DIT rule");
    }
    assert_eq!(s["replay"]["set_point"]["dits_steps"], 0);
}

/// `--force` replaces an earlier replay's OUTDIR and nothing else: not a folder of data (no
/// `summary.json`), not a file (the recording given as `-o`), not an OUTDIR an input lies in.
/// Each refusal is a clean error, and every file is still there afterwards.
#[test]
fn replay_force_replaces_only_an_earlier_outdir() {
    let dir = tmpdir("replay-force");
    let data = dir.join("data");
    std::fs::create_dir_all(&data).unwrap();
    for f in ["obs_at_good.fits", "p2vm.fits", "piezo.fits"] {
        std::fs::copy(root().join("testdata/sim").join(f), data.join(f)).unwrap();
    }
    std::fs::write(data.join("notes.txt"), "night of 2026-12-14").unwrap();
    let text = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let replay = |rec: &std::path::Path, p2vm: &std::path::Path, out: &std::path::Path| {
        run_strings(&[
            "replay".into(),
            text(rec),
            "--p2vm".into(),
            text(p2vm),
            "--piezo".into(),
            text(&data.join("piezo.fits")),
            "-o".into(),
            text(out),
            "--force".into(),
            "--no-plots".into(),
            "-q".into(),
        ])
    };
    let (rec, p2vm) = (data.join("obs_at_good.fits"), data.join("p2vm.fits"));
    let all_there = || {
        for f in ["obs_at_good.fits", "p2vm.fits", "piezo.fits", "notes.txt"] {
            assert!(data.join(f).is_file(), "{f} was deleted");
        }
    };
    assert_clean_failure(&replay(&rec, &p2vm, &data), &["no summary.json", "--force"]);
    all_there();
    assert_clean_failure(&replay(&rec, &p2vm, &rec), &["is a file", "--force"]);
    all_there();
    assert!(
        std::fs::read_dir(&data).unwrap().count() == 4,
        "nothing left behind"
    );

    // An earlier OUTDIR is replaced — unless an input was put in it.
    let out = dir.join("out");
    let o = replay(&rec, &p2vm, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = replay(&rec, &p2vm, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::copy(&p2vm, out.join("p2vm.fits")).unwrap();
    let o = replay(&rec, &out.join("p2vm.fits"), &out);
    assert_clean_failure(&o, &["is inside OUTDIR", "would delete it"]);
    assert!(out.join("p2vm.fits").is_file() && out.join("summary.json").is_file());
    all_there();
}

/// Ctrl-C during a replay leaves nothing: neither OUTDIR nor its staging directory (exit
/// 130). The signal is sent once the staging directory exists (the handler is installed
/// before it is created), so the test does not depend on how fast the machine is; a signal
/// that lands after the products were committed leaves a complete OUTDIR and says so. A
/// staging directory that no running process owns (a replay killed outright) is removed by the
/// next replay into the same OUTDIR.
#[cfg(unix)]
#[test]
fn an_interrupted_replay_leaves_nothing() {
    let dir = tmpdir("replay-interrupt");
    let staging_dirs = || {
        std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .filter(|e| {
                let n = e.file_name().to_string_lossy().to_string();
                n.contains(".partial-") || n.contains(".old-")
            })
            .count()
    };
    let mut interrupted_writing = 0;
    for k in 0..3 {
        let out = dir.join(format!("out{k}"));
        let args = replay_args(&root().join("testdata/sim/obs_at_good.fits"), &out, &["-q"]);
        let mut child = Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
            .args(&args)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let staging = dir.join(format!(".out{k}.partial-{}", child.id()));
        let t0 = std::time::Instant::now();
        while !staging.exists()
            && child.try_wait().unwrap().is_none()
            && t0.elapsed() < std::time::Duration::from_secs(60)
        {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        let _ = Command::new("kill")
            .args(["-INT", &child.id().to_string()])
            .status();
        let o = child.wait_with_output().unwrap();
        let err = stderr(&o);
        match o.status.code() {
            Some(130) if err.contains("interrupted: nothing written") => {
                interrupted_writing += 1;
                assert!(
                    !out.exists(),
                    "an interrupted replay wrote {}",
                    out.display()
                );
            }
            Some(130) => {
                assert!(err.contains("is complete"), "{err}");
                assert!(out.join("summary.json").is_file());
            }
            // The replay ended before the signal.
            Some(0) => assert!(out.join("summary.json").is_file()),
            other => panic!("exit {other:?}: {err}"),
        }
        assert_eq!(staging_dirs(), 0, "a staging directory was left behind");
    }
    assert!(
        interrupted_writing > 0,
        "no replay was interrupted while writing"
    );

    let stale = dir.join(".out.partial-4294967295");
    std::fs::create_dir_all(stale.join("plots")).unwrap();
    let o = run_strings(&replay_args(
        &root().join("testdata/sim/obs_at_good.fits"),
        &dir.join("out"),
        &["-q", "--no-plots"],
    ));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stale.exists() && staging_dirs() == 0);
}

/// NaN pixels on the `outputs` (A, B, C, D) of baseline 23's regions, in `channels` and
/// `frames`, found by their ports and REGNAME.
fn nan_outputs_of_baseline_23(
    b: &mut gravity_ft::io::FrameBlock,
    layout: &gravity_ft::io::Layout,
    outputs: &[&str],
    channels: std::ops::Range<usize>,
    frames: std::ops::Range<usize>,
) {
    let per = b.pix.len() / b.len();
    for (r, region) in layout.regions.iter().enumerate() {
        let mut ports = region.ports;
        ports.sort();
        let output = region.regname.split('-').nth(1).unwrap_or("");
        if ports == [2, 3] && outputs.contains(&output) {
            for j in channels.clone() {
                let px = layout.sizex() * j + r * layout.nx;
                for f in frames.clone() {
                    b.pix[f * per + px..f * per + px + layout.nx].fill(f32::NAN);
                }
            }
        }
    }
}

/// Two dead pixels, outputs A and C of baseline 23 in one of the six channels, for the whole
/// exposure: B and D alone measure one quadrature of Γ only, so that channel is left out of
/// baseline 23's sums. Its S/N is then that of five channels, √(5/6) = 0.913 of the clean
/// one (it was 0.78 in all, untracked, when the channel stayed in); the other baselines and
/// the tracking are unchanged.
#[test]
fn replay_leaves_out_a_channel_two_dead_pixels_cannot_measure() {
    let dir = tmpdir("replay-dead-pixels");
    let rec = sample_changed(
        &dir,
        "dead2.fits",
        |b, layout| {
            let all = 0..b.len();
            nan_outputs_of_baseline_23(b, layout, &["A", "C"], 5..6, all);
        },
        |_| {},
    );
    let clean = replay_sample(&dir.join("clean"), &["--no-plots"]);
    let dead = replay_json(&rec, &dir.join("dead"), &["--no-plots"]);
    assert!(
        num(&dead["replay"], &["excluded_pixels"]) >= 2.0 * 2727.0,
        "{}",
        dead["replay"]
    );
    for b in 0..6 {
        let (c, d) = (&clean["baselines"][b], &dead["baselines"][b]);
        let ratio = num(d, &["median_snr"]) / num(c, &["median_snr"]);
        let expected = if d["baseline"] == "23" {
            (5.0f64 / 6.0).sqrt()
        } else {
            1.0
        };
        // S/N per DIT is a ratio of noisy sums: 3 % covers the channels' unequal flux.
        assert!(
            (ratio / expected - 1.0).abs() < 0.03,
            "baseline {}: S/N ratio {ratio}",
            d["baseline"]
        );
        assert_eq!(d["tracking_ratio"], c["tracking_ratio"], "{d}");
    }
    assert!(dead["products"].to_string().contains("psd.parquet"));
}

/// A raw ESO exposure has no OI_WAVELENGTH: the wavelengths come from the P2VM, and vis.oifits
/// takes the channel spacing as EFF_BAND (noted) instead of failing after the replay. The copy
/// without the extension is made by astropy (`GRAVITY_FT_PYTHON`).
#[test]
fn replay_of_a_recording_without_oi_wavelength() {
    let Some(py) = std::env::var_os("GRAVITY_FT_PYTHON") else {
        eprintln!("GRAVITY_FT_PYTHON not set: skipped");
        return;
    };
    let dir = tmpdir("replay-no-wave");
    let rec = dir.join("no_wave.fits");
    let script = "import sys; from astropy.io import fits; h = fits.open(sys.argv[1]); \
                  del h['OI_WAVELENGTH']; h.writeto(sys.argv[2])";
    let o = Command::new(&py)
        .args(["-c", script])
        .arg(root().join("testdata/sim/obs_at_good.fits"))
        .arg(&rec)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = replay_json(&rec, &dir.join("out"), &["--no-plots"]);
    assert!(
        s["notes"].to_string().contains("no OI_WAVELENGTH"),
        "{}",
        s["notes"]
    );
    let clean = replay_sample(&dir.join("clean"), &["--no-plots"]);
    assert_eq!(
        s["baselines"], clean["baselines"],
        "the wavelengths come from the P2VM"
    );
    assert!(s["products"].to_string().contains("vis.oifits"));
    // EFF_BAND = the mean distance to the neighbouring channels, from EFF_WAVE itself.
    let script = "import sys, numpy as np; from astropy.io import fits; \
                  w = fits.open(sys.argv[1])['OI_WAVELENGTH'].data; \
                  l = w['EFF_WAVE'].astype(float); d = np.abs(np.diff(l)); \
                  e = np.r_[d[0], (d[:-1] + d[1:]) / 2, d[-1]]; \
                  print(np.max(np.abs(w['EFF_BAND'] / e - 1)))";
    let o = Command::new(py)
        .args(["-c", script])
        .arg(dir.join("out/vis.oifits"))
        .output()
        .unwrap();
    let err: f64 = String::from_utf8_lossy(&o.stdout)
        .trim()
        .parse()
        .unwrap_or(f64::NAN);
    // float32 columns: the spacing of float32 wavelengths differs from the float64 one.
    assert!(
        err < 1e-5,
        "EFF_BAND vs channel spacing: {err} ({})",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A night log's truth file holds every exposure's tables (suffixed `_k`): with `--exposure k`
/// it gives that exposure's instrument and snapshot, and the replay reproduces the simulator's
/// commands exactly, as for a single exposure.
#[test]
fn replay_of_a_night_exposure_from_the_nights_truth() {
    let dir = tmpdir("replay-night-truth");
    let night = dir.join("night.mcap");
    simulate_to("night", &night, &["--duration", "1"]);
    let info = run_json(&["--json", "info", night.to_str().unwrap()]);
    let k = info["exposures"]
        .as_array()
        .unwrap()
        .iter()
        .position(|e| e["dpr_type"] == "OBJECT")
        .expect("the night has an observation");
    let truth = dir.join("night.truth.fits");
    let t = truth.to_str().unwrap();
    let k_text = k.to_string();
    let mut args = replay_args(
        &night,
        &dir.join("out"),
        &["--exposure", &k_text, "--initial-state", t, "--no-plots"],
    );
    args[3] = t.into(); // --p2vm: the truth's instrument for exposure k
    args.insert(0, "--json".into());
    let s = run_json(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let rr = &s["replay"];
    assert!(num(rr, &["max_command_diff_sim_rad"]) < 1e-9, "{rr}");
    assert_eq!(rr["state_mismatches"], 0, "{rr}");
}

/// An exposure so short that the PSD, which starts where the loop tracks (DIT 44), leaves fewer
/// DITs than a Welch segment needs (16): every other product, and a note instead of a PSD (it
/// failed at the plot, after the replay).
#[test]
fn replay_of_an_exposure_too_short_for_a_spectrum() {
    let dir = tmpdir("replay-too-short");
    let rec = dir.join("short.fits");
    simulate_observation(&rec, &["--preset", "at-good", "--duration", "0.06"]);
    let s = replay_json(&rec, &dir.join("out"), &[]);
    let notes = s["notes"].to_string();
    assert!(
        notes.contains("fewer than the 16 a spectrum needs"),
        "{notes}"
    );
    assert!(s["psd"].is_null());
    assert!(
        !s["products"].to_string().contains("psd."),
        "{}",
        s["products"]
    );
}

/// A piezo model identified with other telescopes than the recording's (its ESO ISS CONF
/// STATION1..4 against the recording's A0 B2 C1 D0) is refused before anything is written,
/// naming both; with the same stations it is accepted. The copies with stations are made by
/// astropy (`GRAVITY_FT_PYTHON`).
#[test]
fn replay_refuses_a_piezo_model_of_other_telescopes() {
    let Some(py) = std::env::var_os("GRAVITY_FT_PYTHON") else {
        eprintln!("GRAVITY_FT_PYTHON not set: skipped");
        return;
    };
    let dir = tmpdir("replay-piezo-stations");
    let script = "import sys; from astropy.io import fits; h = fits.open(sys.argv[1]); \
                  [h[0].header.set(f'HIERARCH ESO ISS CONF STATION{n + 1}', s) \
                   for n, s in enumerate(sys.argv[3].split())]; h.writeto(sys.argv[2])";
    let sample = root().join("testdata/sim/obs_at_good.fits");
    for (name, stations, ok) in [("ut", "U1 U2 U3 U4", false), ("same", "A0 B2 C1 D0", true)] {
        let piezo = dir.join(format!("piezo_{name}.fits"));
        let o = Command::new(&py)
            .args(["-c", script])
            .arg(root().join("testdata/sim/piezo.fits"))
            .arg(&piezo)
            .arg(stations)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let out = dir.join(format!("out_{name}"));
        let mut args = replay_args(&sample, &out, &["--no-plots", "-q"]);
        args[5] = piezo.to_str().unwrap().into(); // --piezo
        let o = run_strings(&args);
        if ok {
            assert!(o.status.success(), "{}", stderr(&o));
        } else {
            assert_clean_failure(&o, &["piezo_ut.fits", "U1 U2 U3 U4", "A0 B2 C1 D0"]);
            assert!(!out.exists());
        }
    }
}

/// A calibration exposure replays (its estimators are what a noise study wants), with a note
/// that its fringe figures are not an observation's.
#[test]
fn replay_of_a_dark_says_so() {
    let dir = tmpdir("replay-dark");
    let dark = dir.join("dark.fits");
    simulate_to("dark", &dark, &["--duration", "0.3"]);
    let s = replay_json(&dark, &dir.join("out"), &["--no-plots"]);
    let notes = s["notes"].to_string();
    assert!(notes.contains("DARK exposure (ESO DPR TYPE)"), "{notes}");
    let s = replay_sample(&dir.join("obs"), &["--no-plots"]);
    assert!(
        !s["notes"].to_string().contains("ESO DPR TYPE"),
        "{}",
        s["notes"]
    );
}

/// Every output of baseline 23 unusable for 100 frames (NaN pixels in all channels): no
/// residual on those DITs for 23 — its Γ is the masked V2PM's null space, exactly 0, not
/// rounding noise — while the other baselines keep theirs.
#[test]
fn replay_of_a_baseline_with_every_output_lost() {
    let dir = tmpdir("replay-baseline-lost");
    let rec = sample_changed(
        &dir,
        "lost23.fits",
        |b, layout| {
            let nwave = layout.wavelengths_m.len();
            nan_outputs_of_baseline_23(b, layout, &["A", "B", "C", "D"], 0..nwave, 1500..1600);
        },
        |_| {},
    );
    let s = replay_json(&rec, &dir.join("out"), &["--no-plots"]);
    let psd = &s["psd"];
    // Baselines in the order 12, 13, 14, 23, 24, 34; one segment: the whole exposure.
    assert_eq!(psd["residual_segments"][3], 0, "{psd}");
    assert_eq!(psd["residual_segments_skipped"][3], 1, "{psd}");
    // Nor a POL: the phase of rounding noise had passed for one.
    assert_eq!(psd["pol_segments_skipped"][3], 1, "{psd}");
    for b in [0, 1, 2, 4, 5] {
        assert_eq!(psd["residual_segments"][b], 1, "baseline {b}: {psd}");
    }
}

/// A night's unusable stretch (100 frames of NaN pixels, issue "replay", DESIGN.md §10): with
/// the default segment (the whole 3 s exposure) no Welch segment is clean. The replay still
/// writes every product, the PSD table with NaN densities and a note saying why and what to
/// do; with segments of 512 DITs the clean stretches give spectra, and the summary counts the
/// segments left out.
#[test]
fn replay_through_frames_of_nan_pixels() {
    let dir = tmpdir("replay-nan-frames");
    let rec = sample_changed(
        &dir,
        "nan_block.fits",
        |b, _| {
            let per = b.pix.len() / b.len();
            b.pix[1500 * per..1600 * per].fill(f32::NAN);
        },
        |_| {},
    );
    let s = replay_json(&rec, &dir.join("whole"), &[]);
    let notes = s["notes"].to_string();
    assert!(
        notes.contains("no POL PSD for baseline(s) 12, 13, 14, 23, 24, 34"),
        "{notes}"
    );
    assert!(notes.contains("shorter --nperseg"), "{notes}");
    let products = s["products"].to_string();
    assert!(
        products.contains("psd.parquet") && products.contains("vis.oifits"),
        "{products}"
    );
    assert!(!products.contains("psd.png"), "{products}");
    let psd = &s["psd"];
    assert_eq!(
        psd["pol_segments"],
        serde_json::json!([0, 0, 0, 0, 0, 0]),
        "{psd}"
    );
    assert_eq!(psd["pol_segments_skipped"][0], 1, "{psd}");
    // Nor is there a residual on those frames (Φ of no flux is no measurement): the one
    // residual segment is left out too.
    assert_eq!(
        psd["residual_segments"],
        serde_json::json!([0, 0, 0, 0, 0, 0]),
        "{psd}"
    );

    let s = replay_json(&rec, &dir.join("short"), &["--nperseg", "512"]);
    let psd = &s["psd"];
    let kept = psd["pol_segments"][0].as_f64().unwrap();
    let skipped = psd["pol_segments_skipped"][0].as_f64().unwrap();
    // 2683 DITs with a complete POL: 9 segments of 512 overlapping by half, of which those
    // touching DITs 1500–1599 (and the re-anchoring after them) are left out.
    assert_eq!(kept + skipped, 9.0, "{psd}");
    assert!((1.0..=8.0).contains(&skipped) && kept >= 1.0, "{psd}");
    let notes = s["notes"].to_string();
    assert!(
        notes.contains("POL PSD from part of the exposure"),
        "{notes}"
    );
    assert!(s["products"].to_string().contains("psd.png"));
}

/// An OPDC table on another clock (its TIME 300 µs after the frames', more than a quarter of
/// the 1.1 ms frame period): no row matches a frame, and a note says so instead of leaving
/// "0 with OPDC rows" unexplained.
#[test]
fn replay_notes_an_opdc_table_that_matches_no_frame() {
    let dir = tmpdir("replay-opdc-offset");
    let rec = sample_with_opdc(&dir, "shifted.fits", |o| {
        o.time_us.iter_mut().for_each(|t| *t += 300)
    });
    let s = replay_json(&rec, &dir.join("out"), &["--no-plots"]);
    assert_eq!(s["replay"]["n_with_opdc"], 0);
    let notes = s["notes"].to_string();
    assert!(
        notes.contains("only 0 of 2727 frames have an OPDC row within ±275 µs"),
        "{notes}"
    );
    let clean = replay_sample(&dir.join("clean"), &["--no-plots"]);
    assert!(!clean["notes"].to_string().contains("OPDC row within"));
}

/// Missing OPDC columns (issue "replay", bad input): without `PIEZO_DL_OFFSET` the replay still
/// recomputes estimators, states and commands, writes them, and says the POL is unavailable
/// (no PSD, NaN POL figures); without `VLTI_DL_OFFSET` the POL is computed with still delay
/// lines and the summary says so.
#[test]
fn replay_with_opdc_columns_missing() {
    let dir = tmpdir("replay-opdc-columns");
    let r = root();
    let replay =
        |rec: &std::path::Path, out: &std::path::Path| replay_json(rec, out, &["--no-plots"]);
    let full = replay(&r.join("testdata/sim/obs_at_good.fits"), &dir.join("full"));

    let rec = sample_with_opdc(&dir, "no-piezo.fits", |o| {
        o.piezo_dl_offset = None;
        o.sim_u_piezo = None;
    });
    let out = dir.join("no-piezo");
    let s = replay(&rec, &out);
    let notes = s["notes"].to_string();
    assert!(
        notes.contains("POL unavailable: the recording has no PIEZO_DL_OFFSET column"),
        "{notes}"
    );
    assert_eq!(s["replay"]["pol_available"], false);
    let columns = s["replay"]["opdc_columns"].to_string();
    assert!(
        !columns.contains("PIEZO_DL_OFFSET") && columns.contains("STATE"),
        "{columns}"
    );
    assert!(out.join("telemetry.parquet").is_file());
    assert!(!out.join("psd.parquet").exists());
    // The core's own figures do not depend on the recorded commands.
    for b in 0..6 {
        let (a, f) = (&s["baselines"][b], &full["baselines"][b]);
        assert!(a["residual_rms_nm"].is_number() && a["median_snr"].is_number());
        assert_eq!(a["residual_rms_nm"], f["residual_rms_nm"], "baseline {b}");
        assert_eq!(a["median_snr"], f["median_snr"], "baseline {b}");
        assert!(
            a["pol_rms_nm"].is_null(),
            "baseline {b}: POL {}",
            a["pol_rms_nm"]
        );
        assert!(f["pol_rms_nm"].as_f64().unwrap() > 0.0);
    }

    let rec = sample_with_opdc(&dir, "no-dl.fits", |o| {
        o.vlti_dl_offset = None;
        o.sim_dl = None;
    });
    let s = replay(&rec, &dir.join("no-dl"));
    let notes = s["notes"].to_string();
    assert!(notes.contains("no VLTI_DL_OFFSET"), "{notes}");
    assert_eq!(s["replay"]["pol_available"], true);
    assert!(!full["notes"].to_string().contains("VLTI_DL_OFFSET"));
}

/// `fit-atmosphere` on a recording computes the POL through the core as `replay` does: the fit
/// equals the one of replay's `pol.parquet` of the same recording (the table holds µm, the
/// conversion back to rad is exact to rounding); `replay --ar` then uses that fit, with
/// `--dark`.
#[test]
fn fit_atmosphere_on_a_recording_equals_the_fit_of_replays_pol() {
    let dir = tmpdir("fit-rec");
    let out = dir.join("replay");
    replay_sample(&out, &["--no-plots"]);
    let r = root();
    let rec = r.join("testdata/sim/obs_at_good.fits");
    let a = run_json(&[
        "--json",
        "fit-atmosphere",
        rec.to_str().unwrap(),
        "--p2vm",
        r.join("testdata/sim/p2vm.fits").to_str().unwrap(),
        "--piezo",
        r.join("testdata/sim/piezo.fits").to_str().unwrap(),
        "--window",
        "0",
        "-o",
        dir.join("a.fits").to_str().unwrap(),
    ]);
    let b = run_json(&[
        "--json",
        "fit-atmosphere",
        out.join("pol.parquet").to_str().unwrap(),
        "--window",
        "0",
        "-o",
        dir.join("b.fits").to_str().unwrap(),
    ]);
    let (la, lb) = (a["baselines"].as_array(), b["baselines"].as_array());
    let (la, lb) = (la.expect("baselines"), lb.expect("baselines"));
    assert_eq!(la.len(), 6);
    for (x, y) in la.iter().zip(lb) {
        let s2 = (x["sigma2"].as_f64().unwrap(), y["sigma2"].as_f64().unwrap());
        assert!(rel(s2.0, s2.1) < 1e-9, "σ² {s2:?}");
        for (p, q) in x["v"]
            .as_array()
            .unwrap()
            .iter()
            .zip(y["v"].as_array().unwrap())
        {
            assert!((p.as_f64().unwrap() - q.as_f64().unwrap()).abs() < 1e-8);
        }
    }
    // A recording without --p2vm is a clear error.
    let o = run(&[
        "fit-atmosphere",
        rec.to_str().unwrap(),
        "-o",
        dir.join("c.fits").to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["--p2vm"]);

    // replay --ar (that fit as the PD model) --dark (a DARK exposure of the same simulated
    // instrument instead of the P2VM's dark): both are used, named in the summary with their
    // checksums, and the at-good residual stays in its range.
    let dark = dir.join("dark.fits");
    simulate_to(
        "dark",
        &dark,
        &["--duration", "1", "--seed", "11", "--instrument-seed", "1"],
    );
    let a_fits = dir.join("a.fits");
    let s = replay_sample(
        &dir.join("replay-ar"),
        &[
            "--no-plots",
            "--ar",
            a_fits.to_str().unwrap(),
            "--dark",
            dark.to_str().unwrap(),
        ],
    );
    let model = s["pd_model"].as_str().unwrap();
    assert!(
        model.starts_with("AR(30) of") && model.contains("a.fits"),
        "{model}"
    );
    let roles: Vec<&str> = s["inputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["role"].as_str().unwrap())
        .collect();
    assert_eq!(roles, ["recording", "p2vm", "piezo", "ar", "dark"]);
    for b in s["baselines"].as_array().unwrap() {
        let rms = b["residual_rms_nm_noise_subtracted"].as_f64().unwrap();
        assert!((50.0..200.0).contains(&rms), "{b}");
    }
}

/// `--controller` re-runs the loop on the reconstructed POL: the summary reports the chosen
/// controller and the default on the same synthetic loop, per baseline. The default's re-run
/// residual is of the order of the replay's own (the re-run keeps only the piston part of the
/// POL and draws new noise: within a factor 2; tests/it/rerun.rs holds the 10 % comparison with a
/// direct simulation).
#[test]
fn replay_rerun_with_another_controller() {
    let dir = tmpdir("replay-rerun");
    let out = dir.join("out");
    let s = replay_sample(&out, &["--no-plots", "--controller", "recorded-model"]);
    let r = &s["rerun"];
    assert_eq!(r["controller"], "recorded-model");
    for b in 0..6 {
        let measured = s["baselines"][b]["residual_rms_nm_noise_subtracted"]
            .as_f64()
            .unwrap();
        let default = r["default"]["rms_nm_noise_subtracted"][b].as_f64().unwrap();
        let chosen = r["result"]["rms_nm_noise_subtracted"][b].as_f64().unwrap();
        assert!(chosen.is_finite() && chosen > 0.0, "{r}");
        assert!(
            default > 0.5 * measured && default < 2.0 * measured,
            "baseline {b}: re-run {default} nm vs replay {measured} nm"
        );
    }
}

/// `simulate archive`: the files `archive.json` lists are there, read as it says (DPR type,
/// frames, start), the plan is the seed's, the faults are clean errors for `info` while every
/// other file reads; a non-empty folder is refused without `--force`.
#[test]
fn simulate_archive_writes_what_archive_json_says() {
    let d = tmpdir("archive");
    for format in ["mcap", "fits"] {
        let dir = d.join(format);
        let dir_s = dir.to_str().unwrap();
        let args = [
            "--json",
            "simulate",
            "archive",
            "-q",
            "--nights",
            "2",
            "--observations-per-night",
            "1",
            "--duration",
            "1",
            "--faults",
            "--seed",
            "4",
            "--format",
            format,
            "-o",
            dir_s,
        ];
        let printed = run_json(&args);
        let text = std::fs::read_to_string(dir.join("archive.json")).unwrap();
        let a: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(printed, a, "--json prints archive.json");
        assert_eq!(a["format"], format);
        assert_eq!(a["seed"], 4);
        let nights = a["nights"].as_array().unwrap();
        assert_eq!(nights.len(), 2);
        assert_eq!(nights[1]["calibrations_missing"], true);
        let (mut faults, mut good) = (vec![], 0);
        let mut checked = std::collections::HashSet::new();
        for night in nights {
            let ex = night["exposures"].as_array().unwrap();
            let labels: Vec<&str> = ex.iter().map(|e| e["label"].as_str().unwrap()).collect();
            if night["calibrations_missing"] == true {
                assert_eq!(labels, ["SKY", "OBJECT"]);
            } else {
                assert_eq!(
                    labels.iter().filter(|l| l.starts_with("P2VM")).count() % 6,
                    0
                );
                assert!(labels.contains(&"PIEZOTF") && labels.contains(&"SKY"));
            }
            let mut last = 0i64;
            for e in ex {
                let file = dir.join(e["file"].as_str().unwrap());
                assert!(file.is_file(), "{}", file.display());
                assert!(dir.join(e["truth"].as_str().unwrap()).is_file());
                let start = e["start_ns"].as_i64().unwrap();
                assert!(start > last);
                last = start;
                let first = checked.insert(file.clone());
                let o = first.then(|| run(&["--json", "info", file.to_str().unwrap()]));
                if let Some(f) = e["fault"].as_str() {
                    faults.push(f.to_string());
                    let o = o.expect("a fault is a file of its own");
                    assert!(!o.status.success(), "{f} file read: {}", file.display());
                    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
                    continue;
                }
                if let Some(o) = o {
                    assert!(o.status.success(), "{}: {}", file.display(), stderr(&o));
                }
                good += 1;
                let rec = gravity_ft::io::open_recording(
                    &file,
                    e["exposure_in_file"].as_u64().map(|k| k as usize),
                )
                .unwrap();
                let h = rec.header();
                assert_eq!(h.string("ESO DPR TYPE"), e["dpr_type"].as_str());
                assert_eq!(h.string("ESO PCR ACQ START"), e["start"].as_str());
                // (serde_json's float parsing is not exactly round-trip: compare to 1 µs.)
                let mjd = h.float("MJD-OBS").unwrap();
                assert!((mjd - e["mjd_obs"].as_f64().unwrap()).abs() * 86_400.0 < 1e-6);
                assert_eq!(rec.n_frames() as u64, e["frames"].as_u64().unwrap());
                if e["label"] == "OBJECT" {
                    let kmag = e["kmag"].as_f64().unwrap();
                    assert!((h.float("ESO FT ROBJ MAG").unwrap() - kmag).abs() < 1e-9);
                    assert_eq!(h.string("OBJECT"), e["object"]["name"].as_str());
                    let rate = 1.0 / h.float("ESO FT RATE").unwrap();
                    assert!((rate - e["rate_hz"].as_f64().unwrap()).abs() < 1e-6);
                }
            }
        }
        faults.sort();
        assert_eq!(faults, ["corrupt", "truncated"]);
        assert!(good > 15);
        // A second run into the same folder is refused; with --force it rewrites the same
        // archive.
        let o = run(&args[1..]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("--force"), "{}", stderr(&o));
        let mut forced = args.to_vec();
        forced.push("--force");
        let again = run_json(&forced);
        assert_eq!(again["nights"], a["nights"], "same seed, same archive");
    }
}

/// PMOIRED (the model-fitting tool GRAVITY users have, installed by `.ci/run`) fits the
/// `binary` preset (6 mas at PA 30°, flux ratio 0.6, on the AT small configuration) from
/// gravity-ft's OIFITS, calibrated by a point source observed as an independent exposure
/// (another atmosphere: tests/python/check_pmoired.py divides V2, subtracts closure phases).
/// This holds the whole geometry together: the simulator's visibilities on the projected
/// baselines of each DIT and the OIFITS UCOORD/VCOORD of each row, with the sign of the phase
/// that PMOIRED assumes (a sign error mirrors the PA to 210°, a wrong baseline moves the
/// separation). Tolerances are the issue's (3 %, 2°, 0.02). Measured with 10 s exposures and
/// calibrator seeds 2 and 3: 5.991–5.996 mas, 30.12–30.20°, f = 0.606–0.607 (30 s: 5.998–6.001
/// mas, 30.00–30.07°, f = 0.602).
#[test]
fn pmoired_fits_the_binary_preset() {
    let Some(py) = std::env::var_os("GRAVITY_FT_PYTHON") else {
        eprintln!("GRAVITY_FT_PYTHON not set: skipped");
        return;
    };
    let dir = tmpdir("pmoired-binary");
    let piezo = root().join("testdata/sim/piezo.fits");
    let mut vis = Vec::new();
    for (name, preset, seed) in [("binary", "binary", "1"), ("calibrator", "at-good", "2")] {
        let rec = dir.join(format!("{name}.fits"));
        let truth = dir.join(format!("{name}.truth.fits"));
        let o = run(&[
            "simulate",
            "observation",
            "--preset",
            preset,
            "--duration",
            "10",
            "--seed",
            seed,
            "-q",
            "-o",
            rec.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let out = dir.join(format!("out-{name}"));
        let o = run(&[
            "replay",
            rec.to_str().unwrap(),
            "--p2vm",
            truth.to_str().unwrap(),
            "--piezo",
            piezo.to_str().unwrap(),
            "--tables",
            "minimal",
            "--no-plots",
            "-q",
            "-o",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        vis.push(out.join("vis.oifits"));
    }
    let o = Command::new(&py)
        .arg(root().join("tests/python/check_pmoired.py"))
        .arg(&vis[0])
        .arg(&vis[1])
        .arg(&dir)
        .env("MPLBACKEND", "Agg")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let fit: Value = text
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no JSON from check_pmoired.py: {text}"));
    eprintln!("PMOIRED: {fit}");
    assert_eq!(fit["datasets"], 1, "one dataset (INSNAME GRAVITY_FT)");
    // The AT small configuration's projected baselines: 11–34 m near the meridian.
    assert!(num(&fit, &["baseline_min_m"]) > 10.0 && num(&fit, &["baseline_max_m"]) < 36.0);
    let sep = num(&fit, &["separation_mas"]);
    let pa = num(&fit, &["position_angle_deg"]);
    let f = num(&fit, &["flux_ratio"]);
    assert!((sep / 6.0 - 1.0).abs() < 0.03, "separation {sep} mas");
    assert!((pa - 30.0).abs() < 2.0, "position angle {pa}°");
    assert!((f - 0.6).abs() < 0.02, "flux ratio {f}");
}

/// The keywords DESIGN.md §7 and §11 "Raw files" list for every raw file, and those only an
/// exposure on sky has (the target, the conditions).
const RAW_KEYWORDS: &[&str] = &[
    "ORIGIN",
    "TELESCOP",
    "INSTRUME",
    "OBJECT",
    "DATE-OBS",
    "MJD-OBS",
    "EXPTIME",
    "ARCFILE",
    "LST",
    "ESO DPR CATG",
    "ESO DPR TYPE",
    "ESO DPR TECH",
    "ESO TPL START",
    "ESO INS POLA MODE",
    "ESO FT POLA MODE",
    "ESO INS SPEC RES",
    "ESO INS FILT2 NAME",
    "ESO INS OPTI1 NAME",
    "ESO INS FDDL WINDOW",
    "ESO INS TIM1 START",
    "ESO INS TIM1 PERIOD",
    "ESO INS DET3 GAIN",
    "ESO INS SHUT11 ST",
    "ESO INS SHUT12 ST",
    "ESO INS SHUT13 ST",
    "ESO INS SHUT14 ST",
    "ESO DET2 NDIT",
    "ESO DET3 NDIT",
    "ESO DET2 SEQ1 DIT",
    "ESO DET3 SEQ1 DIT",
    "ESO FT RATE",
    "ESO PCR ACQ START",
    "ESO PCR ACQ END",
    "ESO ISS GEOLAT",
    "ESO ISS GEOLON",
    "ESO ISS GEOELEV",
];
const SKY_KEYWORDS: &[&str] = &[
    "RA",
    "DEC",
    "EQUINOX",
    "ESO FT ROBJ NAME",
    "ESO FT ROBJ ALPHA",
    "ESO FT ROBJ DELTA",
    "ESO FT ROBJ MAG",
    "ESO ISS AMBI FWHM START",
    "ESO ISS AMBI TAU0 START",
];

/// `YYYY-MM-DDThh:mm:ss` followed by a fraction when `fraction`.
fn is_iso_time(s: &str, fraction: bool) -> bool {
    let b = s.as_bytes();
    let digits =
        |r: std::ops::Range<usize>| r.clone().all(|i| b.get(i).is_some_and(u8::is_ascii_digit));
    let base = b.len() >= 19
        && digits(0..4)
        && b[4] == b'-'
        && digits(5..7)
        && b[7] == b'-'
        && digits(8..10)
        && b[10] == b'T'
        && digits(11..13)
        && b[13] == b':'
        && digits(14..16)
        && b[16] == b':'
        && digits(17..19);
    if fraction {
        base && b.len() > 20 && b[19] == b'.' && digits(20..b.len())
    } else {
        base && b.len() == 19
    }
}

/// Every simulated raw file, each scenario and each exposure of a night log, has the keyword
/// set of DESIGN.md §7/§11 "Raw files". The keywords it shares with the ESO pipeline's files in
/// `testdata/eso` have ESO's value type (string, real, integer, logical) there; formats are
/// ESO's (ISO times, ARCFILE, `hhmmss.ss`/`±ddmmss.ss`); station coordinates are those of the
/// VLTI station table; each exposure's times follow its own start.
#[test]
fn simulated_raw_files_have_the_eso_raw_keywords() {
    use gravity_ft::io::KeyValue;
    let dir = tmpdir("raw-keywords");
    let eso =
        gravity_ft::io::fits::read_primary_header(&root().join("testdata/eso/gravi_p2vm_map.fits"))
            .unwrap();
    let kind = |v: &KeyValue| match v {
        KeyValue::Str(_) => "string",
        KeyValue::Float(_) => "real",
        KeyValue::Int(_) => "integer",
        KeyValue::Bool(_) => "logical",
    };
    let mut headers: Vec<(String, gravity_ft::io::Header)> = Vec::new();
    for (name, extra) in [
        ("observation", &["--preset", "ut-vibrations"][..]),
        ("dark", &[][..]),
        ("sky", &[][..]),
        ("flat", &["--beam", "2"][..]),
        ("p2vm", &["--pair", "13"][..]),
        ("piezotf", &[][..]),
        ("vltitf", &[][..]),
        ("wave", &[][..]),
    ] {
        let path = dir.join(format!("{name}.fits"));
        let mut args = vec!["simulate", name, "--duration", "0.3", "-q", "-o"];
        args.push(path.to_str().unwrap());
        args.extend_from_slice(extra);
        let o = run(&args);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        headers.push((
            name.to_string(),
            gravity_ft::io::fits::read_primary_header(&path).unwrap(),
        ));
    }
    let night = dir.join("night.mcap");
    let o = run(&[
        "simulate",
        "night",
        "--duration",
        "0.3",
        "--piezotf-duration",
        "0.5",
        "--observations",
        "at-good,binary",
        "-q",
        "-o",
        night.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let log = gravity_ft::io::mcap::NightLog::open(&night).unwrap();
    let n_night = log.exposures().len();
    assert!(n_night >= 15, "{n_night} exposures");
    for k in 0..n_night {
        let rec = gravity_ft::io::open_recording(&night, Some(k)).unwrap();
        headers.push((format!("night #{k}"), rec.header().clone()));
    }

    let mut checked_types = 0;
    for (name, h) in &headers {
        let dpr = h.string("ESO DPR TYPE").unwrap_or_default().to_string();
        let on_sky = dpr.starts_with("OBJECT") || dpr.starts_with("SKY");
        let keys = RAW_KEYWORDS
            .iter()
            .chain(if on_sky { SKY_KEYWORDS } else { &[] });
        for k in keys {
            assert!(h.get(k).is_some(), "{name} ({dpr}): no {k}");
        }
        for n in 1..=4 {
            let st = h
                .string(&format!("ESO ISS CONF STATION{n}"))
                .unwrap_or_else(|| panic!("{name}: no ESO ISS CONF STATION{n}"));
            let want = gravity_ft::astro::vlti_station_wsu(st).unwrap();
            for (a, w) in ["X", "Y", "Z"].iter().zip(want) {
                let v = h.float(&format!("ESO ISS CONF T{n}{a}"));
                assert_eq!(v, Some(w), "{name}: ESO ISS CONF T{n}{a} of {st}");
            }
        }
        // ESO writes TYPE with its mode (`OBJECT,SINGLE`) and DPR TECH INTERFEROMETRY.
        if dpr.starts_with("OBJECT") || dpr.starts_with("SKY") {
            assert!(dpr.ends_with(",SINGLE"), "{name}: DPR TYPE {dpr}");
        }
        for k in [
            "DATE-OBS",
            "ESO PCR ACQ START",
            "ESO PCR ACQ END",
            "ESO INS TIM1 START",
        ] {
            let v = h.string(k).unwrap_or_default();
            assert!(is_iso_time(v, true), "{name}: {k} = {v:?}");
        }
        let tpl = h.string("ESO TPL START").unwrap_or_default();
        assert!(is_iso_time(tpl, false), "{name}: ESO TPL START = {tpl:?}");
        let arc = h.string("ARCFILE").unwrap_or_default();
        assert!(
            arc.starts_with("GRAVI.")
                && arc.ends_with(".fits")
                && is_iso_time(&arc[6..arc.len() - 5], true),
            "{name}: ARCFILE = {arc:?}"
        );
        // MJD-OBS is DATE-OBS.
        let t = gravity_ft::io::UtcTime::parse_iso(h.string("DATE-OBS").unwrap()).unwrap();
        assert!(
            (t.mjd() - h.float("MJD-OBS").unwrap()).abs() < 1e-8,
            "{name}: MJD-OBS"
        );
        if on_sky {
            let a = h.string("ESO FT ROBJ ALPHA").unwrap();
            let d = h.string("ESO FT ROBJ DELTA").unwrap();
            let ok_a = a.len() == 9 && a.as_bytes()[6] == b'.';
            let ok_d = d.len() == 10
                && (d.starts_with('+') || d.starts_with('-'))
                && d.as_bytes()[7] == b'.';
            assert!(ok_a && ok_d, "{name}: ROBJ ALPHA/DELTA {a:?} {d:?}");
        }
        // Value types of the keywords ESO's files have too.
        for kw in &h.keywords {
            if let Some(ev) = eso.get(&kw.name) {
                let (ours, theirs) = (kind(&kw.value), kind(ev));
                // A real written without a fraction reads back as an integer in either file.
                let compatible = ours == theirs || (theirs == "real" && ours == "integer");
                assert!(
                    compatible,
                    "{name}: {} is {ours}, ESO's is {theirs}",
                    kw.name
                );
                checked_types += 1;
            }
        }
    }
    // Each exposure of the night has its own start.
    let starts: std::collections::BTreeSet<_> = headers
        .iter()
        .filter(|(n, _)| n.starts_with("night"))
        .map(|(_, h)| h.string("ESO PCR ACQ START").unwrap().to_string())
        .collect();
    assert_eq!(starts.len(), n_night, "one start per exposure");
    eprintln!(
        "{} files, {checked_types} keyword types compared with ESO's",
        headers.len()
    );
    assert!(checked_types > 20 * headers.len(), "{checked_types}");
}

/// One writer for every product file (issue #18 item 2, `gravity_ft::io::atomic`): `simulate`
/// interrupted by SIGINT while it writes leaves no temporary file (exit 130); killed by
/// SIGKILL it leaves one, which the next `simulate` into the same place removes as it
/// completes; `-o` into a folder that does not exist is an error naming it, for a file
/// product and for a folder product, and creates nothing.
#[cfg(unix)]
#[test]
fn product_files_are_whole_or_absent() {
    let dir = tmpdir("atomic-writers");
    let leftovers = || -> Vec<String> {
        std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().to_string())
            .filter(|n| n.ends_with(".tmp") || n.contains(".partial"))
            .collect()
    };
    let obs = dir.join("obs.fits");
    let sim = || {
        Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
            .args([
                "simulate",
                "observation",
                "--duration",
                "60",
                "-q",
                "--force",
                "-o",
            ])
            .arg(&obs)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    // Wait until the writer's temporary file exists (or the process ended).
    let wait_for_tmp = |child: &mut std::process::Child| {
        let t0 = std::time::Instant::now();
        while leftovers().is_empty()
            && child.try_wait().unwrap().is_none()
            && t0.elapsed() < std::time::Duration::from_secs(60)
        {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    };
    for signal in ["-INT", "-TERM"] {
        let mut child = sim();
        wait_for_tmp(&mut child);
        assert!(!leftovers().is_empty(), "no temporary file seen");
        let _ = Command::new("kill")
            .args([signal, &child.id().to_string()])
            .status();
        let o = child.wait_with_output().unwrap();
        assert_eq!(o.status.code(), Some(130), "{signal}: {}", stderr(&o));
        assert!(stderr(&o).contains("interrupted"), "{}", stderr(&o));
        assert_eq!(leftovers(), Vec::<String>::new(), "{signal} left a file");
        assert!(!obs.exists());
    }
    // SIGKILL: nothing can clean up; the next writer of obs.fits does.
    let mut child = sim();
    wait_for_tmp(&mut child);
    let _ = Command::new("kill")
        .args(["-KILL", &child.id().to_string()])
        .status();
    let _ = child.wait();
    let left = leftovers();
    assert_eq!(left.len(), 1, "{left:?}");
    assert!(left[0].starts_with(".obs.fits.") && left[0].ends_with(".tmp"));
    let o = run(&[
        "simulate",
        "observation",
        "--duration",
        "0.2",
        "-q",
        "-o",
        obs.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(obs.is_file());
    assert_eq!(
        leftovers(),
        Vec::<String>::new(),
        "the killed writer's file stayed"
    );

    // -o into a folder that does not exist.
    let missing = dir.join("no/such");
    let o = run(&[
        "simulate",
        "observation",
        "--duration",
        "0.2",
        "-q",
        "-o",
        missing.join("obs.fits").to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("does not exist"),
        "{}",
        stderr(&o)
    );
    let out = missing.join("replay-out");
    let o = run_strings(&replay_args(
        &root().join("testdata/sim/obs_at_good.fits"),
        &out,
        &["-q"],
    ));
    assert!(
        !o.status.success() && stderr(&o).contains("does not exist"),
        "{}",
        stderr(&o)
    );
    assert!(!dir.join("no").exists(), "a tree was created");
}

/// A night log whose writer died (issue #18 item 3): cut short at several places, it opens by
/// walking its chunks; every exposure it holds whole reads exactly as in the complete log
/// (frames, times, OPDC), the one it ends in is reported with what it lacks (`info`, and a
/// failed entry of `batch`), and a log cut before its first whole chunk stays an error naming
/// the file.
#[test]
fn a_truncated_night_log_loses_only_what_is_lost() {
    use gravity_ft::io::mcap::NightLog;
    use gravity_ft::io::{FrameBlock, Recording};
    let dir = tmpdir("truncated-night");
    let full = dir.join("full.mcap");
    let o = run(&[
        "simulate",
        "night",
        "--duration",
        "0.5",
        "--piezotf-duration",
        "1",
        "--observations",
        "at-good",
        "-q",
        "-o",
        full.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let whole = NightLog::open(&full).unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let read_all = |log: &NightLog, k: usize| {
        let mut rec = log.exposure(k).unwrap();
        let mut block = FrameBlock::default();
        rec.read_frames(0, rec.n_frames(), &mut block).unwrap();
        (
            block.time_us.clone(),
            block.pix.clone(),
            rec.opdc().unwrap(),
        )
    };
    let mut seen_incomplete = 0;
    for fraction in [0.35, 0.6, 0.93] {
        let cut = dir.join(format!("cut{fraction}.mcap"));
        std::fs::write(&cut, &bytes[..(bytes.len() as f64 * fraction) as usize]).unwrap();
        let log = NightLog::open(&cut).unwrap_or_else(|e| panic!("{fraction}: {e}"));
        let n = log.exposures().len();
        assert!(
            n >= 1 && n <= whole.exposures().len(),
            "{fraction}: {n} exposures"
        );
        for (k, info) in log.exposures().iter().enumerate() {
            match &info.incomplete {
                None => {
                    assert_eq!(info, &whole.exposures()[k], "{fraction}: exposure {k}");
                    assert!(
                        read_all(&log, k) == read_all(&whole, k),
                        "{fraction}: exposure {k}"
                    );
                }
                Some(what) => {
                    // Only the last one can be cut, and it says what it holds.
                    assert_eq!(k, n - 1, "{fraction}: {what}");
                    assert!(
                        what.contains("frames") && what.contains("EXPOSURE_END"),
                        "{what}"
                    );
                    assert!(
                        info.n_frames < whole.exposures()[k].n_frames
                            || n < whole.exposures().len()
                    );
                    let e = match log.exposure(k) {
                        Ok(_) => panic!("{fraction}: the cut exposure {k} opened"),
                        Err(e) => e.to_string(),
                    };
                    assert!(e.contains("incomplete") && e.contains("cut"), "{e}");
                    seen_incomplete += 1;
                }
            }
        }
        let v = run_json(&["--json", "info", cut.to_str().unwrap()]);
        let listed =
            v["exposures"].as_array().unwrap().len() + v["incomplete"].as_array().unwrap().len();
        assert_eq!(listed, n, "{v}");
    }
    assert!(seen_incomplete > 0, "no cut fell inside an exposure");
    // batch: the whole exposures done, the cut one a failed entry naming the file.
    let o = Command::new(env!("CARGO_BIN_EXE_gravity-ft"))
        .current_dir(&dir)
        .args(["--json", "batch", "cut0.93.mcap", "-o", "OUT", "-q"])
        .output()
        .unwrap();
    let m: Value =
        serde_json::from_slice(&std::fs::read(dir.join("OUT/manifest.json")).unwrap()).unwrap();
    let failed: Vec<&Value> = m["entries"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["status"] == "failed")
        .collect();
    assert!(
        failed
            .iter()
            .any(|e| e["message"].as_str().unwrap().contains("incomplete")),
        "{}",
        stderr(&o)
    );
    // Cut inside the header: no whole chunk, an error naming the file.
    let tiny = dir.join("tiny.mcap");
    std::fs::write(&tiny, &bytes[..64]).unwrap();
    let e = NightLog::open(&tiny).unwrap_err().to_string();
    assert!(e.contains("tiny.mcap"), "{e}");
}

#[test]
fn tables_the_parquet_decoder_panics_on_are_clean_errors() {
    // Files found by fuzzing (fuzz/README.md) on which the `parquet` crate panics: the reader
    // turns the panic into an error naming the file, and nothing of the panic is printed.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/regressions/parquet");
    let d = tmpdir("parquet-panics");
    for name in [
        "panic_bit_util_read_num_bytes.parquet",
        "panic_dict_decoder_unset.parquet",
        "panic_negative_column_start.parquet",
    ] {
        let f = dir.join(name);
        let out = d.join(format!("{name}.ar.fits"));
        let o = run(&[
            "fit-atmosphere",
            f.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        assert_clean_failure(&o, &[name]);
        assert!(!out.exists(), "{name}: a product was written");
    }
}
