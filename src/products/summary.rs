//! What a replay reports: `summary.json` (serde, the same bytes as the CLI wrote before the
//! products moved into the library), its human-readable text, and the checksums of the inputs
//! it names. Apart from the observer so that a batch can read and aggregate summaries without
//! the streaming machinery.

use super::error::{Context, Result};
use crate::analysis::rerun::RerunResult;
use crate::config::CoreConfig;
use crate::geometry::{BASELINE_NAMES, N_BASE};
use crate::replay::ReplayStats;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Checksum of the input files in `summary.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ChecksumAlgorithm {
    /// BLAKE3 (`b3sum`, Python `blake3`): about 5 GB/s here, 4× faster than SHA-256.
    #[default]
    Blake3,
    /// SHA-256 (`sha256sum`, Python `hashlib`).
    Sha256,
}

/// One input file.
#[derive(Debug, Serialize)]
pub struct InputFile {
    /// Role.
    pub role: String,
    /// Path.
    pub path: String,
    /// BLAKE3 of the file (`--checksum blake3`, the default), as `b3sum` prints it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blake3: Option<String>,
    /// SHA-256 of the file (`--checksum sha256`), as `sha256sum` prints it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
    /// Size in bytes.
    pub bytes: u64,
}

/// Per-baseline figures of the exposure.
#[derive(Debug, Serialize)]
pub struct BaselineSummary {
    /// Baseline.
    pub baseline: &'static str,
    /// Residual RMS (nm), raw.
    pub residual_rms_nm: f64,
    /// Residual RMS with the measurement noise subtracted (nm).
    pub residual_rms_nm_noise_subtracted: f64,
    /// Measurement noise (nm).
    pub noise_nm: f64,
    /// POL RMS (nm).
    pub pol_rms_nm: f64,
    /// Median S/N.
    pub median_snr: f64,
    /// Tracking ratio.
    pub tracking_ratio: f64,
    /// Fringe jumps.
    pub fringe_jumps: u32,
    /// Drop-outs.
    pub dropouts: u32,
    /// Contrast loss.
    pub contrast_loss: f64,
    /// POL PSD power law: exponent.
    pub pol_psd_slope: f64,
    /// POL PSD power law: µm²/Hz at 1 Hz.
    pub pol_psd_amplitude: f64,
    /// Rejection −3 dB cut-off (Hz).
    pub cutoff_3db_hz: f64,
    /// Corrections of the POL's fringe order (within a stretch, against R·Ψ).
    pub pol_order_changes: u32,
    /// The residual's set point: `"STEPS"`, `"DIT rule"` or `"mixed"`.
    pub set_point: &'static str,
}

/// The re-run with another controller.
#[derive(Debug, Serialize)]
pub struct RerunSummary {
    /// Controller requested.
    pub controller: String,
    /// Its result.
    pub result: RerunResult,
    /// The default controller on the same synthetic loop, for comparison.
    pub default: RerunResult,
}

/// `summary.json`.
#[derive(Debug, Serialize)]
pub struct Summary {
    /// Tool and version.
    pub tool: String,
    /// The command line (provenance: differs between two runs on the same inputs).
    pub command_line: String,
    /// When the replay started, UTC ISO (provenance).
    pub started: String,
    /// The host it ran on (provenance).
    pub host: String,
    /// Input files with checksums.
    pub inputs: Vec<InputFile>,
    /// Exposure of a night log.
    pub exposure: Option<usize>,
    /// The exposure's identity, as its tables' key-value metadata has it (docs/formats.md).
    pub identity: serde_json::Map<String, serde_json::Value>,
    /// Photons, K magnitude, DIT and duration of the exposure (what `gravity-ft report`
    /// needs of it).
    pub exposure_stats: ExposureStats,
    /// Frames, OPDC rows, gaps, command differences...
    pub replay: ReplayStats,
    /// The PD model in use.
    pub pd_model: String,
    /// Per baseline, whole exposure.
    pub baselines: Vec<BaselineSummary>,
    /// Exposure: mean of the six baselines' noise-subtracted residual (nm).
    pub exposure_residual_rms_nm: f64,
    /// What the residual figures (`baselines`, `residuals.parquet`) are: the recorded loop's,
    /// against its set point, whose modulation came from `STEPS`, the `DIT rule` or both
    /// (`mixed`). What another controller would reach is `rerun`'s, on a synthetic loop.
    pub residual_set_point: &'static str,
    /// Visibilities: frames, cycles, whether the exposure could be debiased.
    pub visibilities: VisSummary,
    /// The Welch spectra's segments (`None`: no DIT with a complete POL, no PSD).
    pub psd: Option<PsdSummary>,
    /// Re-run with another controller.
    pub rerun: Option<RerunSummary>,
    /// Products written.
    pub products: Vec<String>,
    /// Notes.
    pub notes: Vec<String>,
    /// The effective core configuration.
    pub config: CoreConfig,
}

/// What an exposure's photons and timing were (`summary.json`'s `exposure_stats`): Fig.
/// "fig:Photons" and Fig. "fig:SNR" are made of these.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ExposureStats {
    /// K magnitude of the FT target, `ESO FT ROBJ MAG` (NaN, written null, without it).
    pub kmag: f64,
    /// Detector integration time, `ESO DET3 SEQ1 DIT` (s; NaN without it).
    pub dit_s: f64,
    /// Recorded duration: frames / frame rate (s).
    pub duration_s: f64,
    /// Gain used (ADU/e⁻).
    pub gain_adu_per_e: f64,
    /// Mean flux estimate F_t per telescope (P2VM outputs summed over channels, ADU per DIT),
    /// over the DITs where it is finite.
    pub flux_adu_per_dit: [f64; 4],
    /// The same over the gain: photo-electrons detected per telescope per DIT, one per
    /// detected photon.
    pub photons_per_dit: [f64; 4],
    /// Per second at the frame rate.
    pub photons_per_s: [f64; 4],
}

/// The Welch estimate of `psd.parquet` (Hann, 50 % overlap, DESIGN.md §5).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct PsdSummary {
    /// First DIT in the spectra: the first with a complete POL where the loop tracks and every
    /// tracked baseline has a residual.
    pub first_dit: usize,
    /// Segment length used: `--nperseg`, or the DITs from `first_dit` on when fewer.
    pub nperseg: usize,
    /// `--nperseg`.
    pub nperseg_requested: usize,
    /// Segments averaged into each baseline's POL PSD.
    pub pol_segments: [usize; N_BASE],
    /// Segments left out of each baseline's POL PSD: they hold a DIT without POL (a gap, a
    /// frame of unusable pixels, a NaN command).
    pub pol_segments_skipped: [usize; N_BASE],
    /// Segments averaged into each baseline's residual PSD.
    pub residual_segments: [usize; N_BASE],
    /// Segments left out of each residual PSD: they hold an untracked DIT or one without POL.
    pub residual_segments_skipped: [usize; N_BASE],
}

/// Visibility counts.
#[derive(Debug, Serialize)]
pub struct VisSummary {
    /// Science frames with raw visibilities.
    pub frames: usize,
    /// Debiased cycles.
    pub cycles: usize,
    /// Exposure debiased.
    pub exposure_debiased: bool,
    /// DITs skipped.
    pub dits_skipped: usize,
}

impl Summary {
    /// The human-readable summary.
    pub fn human_text(&self, outdir: &Path) -> String {
        let mut s = format!(
            "replayed {} frames ({} with OPDC rows){}\n",
            self.replay.n_frames,
            self.replay.n_with_opdc,
            if self.replay.pol_available {
                String::new()
            } else {
                format!(
                    "; POL unavailable: the recording has no {}",
                    missing_opdc(&self.replay)
                )
            }
        );
        if let Some(d) = self.replay.max_command_diff_sim_rad {
            s.push_str(&format!(
                "recomputed commands vs SIM_U_PIEZO: max |Δ| = {d:.3e} rad\n"
            ));
        }
        if let Some(d) = self.replay.max_command_diff_volts {
            s.push_str(&format!(
                "recomputed commands vs PIEZO_DL_OFFSET: max |Δ| = {d:.3e} V\n"
            ));
        }
        let compared = self.replay.max_command_diff_sim_rad.is_some()
            || self.replay.max_command_diff_volts.is_some();
        if compared && !self.inputs.iter().any(|f| f.role == "initial_state") {
            // Large differences are then expected, and users ask why.
            s.push_str(
                "  (the core started from rest, not from the recorded loop's state at its first \
                 frame;\n   --initial-state FILE.truth.fits reproduces a simulated loop's commands)\n",
            );
        }
        let sp = self.baselines.first().map_or("STEPS", |b| b.set_point);
        s.push_str(&format!(
            "residual of the recorded loop, against its set point ({}):\n",
            match sp {
                "STEPS" => "the recorded STEPS modulation",
                "DIT rule" => "modulation by the DIT rule, no usable STEPS",
                _ => "the recorded STEPS, the DIT rule where it had none",
            }
        ));
        s.push_str(
            "baseline  residual nm (noise-sub.)  POL nm  S/N   tracking  jumps  POL order fixes\n",
        );
        for b in &self.baselines {
            s.push_str(&format!(
                "{:>8}  {:>11.1} ({:>8.1})  {:>6.0}  {:>5.1}  {:>7.1} %  {:>5}  {:>15}\n",
                b.baseline,
                b.residual_rms_nm,
                b.residual_rms_nm_noise_subtracted,
                b.pol_rms_nm,
                b.median_snr,
                100.0 * b.tracking_ratio,
                b.fringe_jumps,
                b.pol_order_changes
            ));
        }
        if let Some(r) = &self.rerun {
            // Both figures come from the closed loop re-run in simulation on the POL (not from
            // the replay's residual above): the configured model's, then the chosen one's.
            s.push_str(&format!(
                "re-run on the POL, noise-subtracted residual, default model → {}:",
                r.controller
            ));
            for b in 0..N_BASE {
                s.push_str(&format!(
                    " {} {:.0}→{:.0} nm",
                    BASELINE_NAMES[b],
                    r.default.rms_nm_noise_subtracted[b],
                    r.result.rms_nm_noise_subtracted[b]
                ));
            }
            s.push('\n');
        }
        for n in &self.notes {
            s.push_str(&format!("note: {n}\n"));
        }
        s.push_str(&format!("products in {}\n", outdir.display()));
        s
    }
}

/// The checksum of each (role, file).
pub fn checksums(
    files: Vec<(&'static str, PathBuf)>,
    algorithm: ChecksumAlgorithm,
) -> Result<Vec<InputFile>> {
    files
        .iter()
        .map(|(role, p)| checksum(role, p, algorithm))
        .collect()
}

fn checksum(role: &str, path: &Path, algorithm: ChecksumAlgorithm) -> Result<InputFile> {
    use sha2::Digest;
    let context = || format!("reading {}", path.display());
    let (bytes, blake3, sha256) = match algorithm {
        ChecksumAlgorithm::Blake3 => {
            let mut h = blake3::Hasher::new();
            let bytes = crate::io::for_each_piece(path, &mut |piece| {
                h.update(piece);
            })
            .with_context(context)?;
            (bytes, Some(h.finalize().to_hex().to_string()), None)
        }
        ChecksumAlgorithm::Sha256 => {
            let mut h = sha2::Sha256::new();
            let bytes = crate::io::for_each_piece(path, &mut |piece| h.update(piece))
                .with_context(context)?;
            (bytes, None, Some(format!("{:x}", h.finalize())))
        }
    };
    Ok(InputFile {
        role: role.into(),
        path: path.display().to_string(),
        blake3,
        sha256,
        bytes,
    })
}

/// What the recording lacks for the POL: the whole OPDC table, or its PIEZO_DL_OFFSET.
pub(super) fn missing_opdc(stats: &ReplayStats) -> &'static str {
    if stats.opdc_columns.is_empty() {
        "OPDC table"
    } else {
        "PIEZO_DL_OFFSET column in its OPDC table"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The published BLAKE3 and SHA-256 digests of "" and "abc", and those of a 9 MiB + 17 B
    /// file (which crosses the 1 MiB pieces of `for_each_piece`) as the Python `blake3` package
    /// and `hashlib` give them.
    #[test]
    fn checksums_are_the_reference_digests() {
        let dir = std::env::temp_dir().join(format!("gft-checksum-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let big: Vec<u8> = (0..9 * 1024 * 1024 + 17).map(|i| (i % 251) as u8).collect();
        let cases: [(&[u8], &str, &str); 3] = [
            (
                b"",
                "af1349b9f5f9a1a6a0404dea36dcc9499bcb25c9adc112b7cc9a93cae41f3262",
                "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855",
            ),
            (
                b"abc",
                "6437b3ac38465133ffb63b75273a8db548c558465d79db03fd359c6cd5bd9d85",
                "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad",
            ),
            (
                &big,
                "55acc923d408c025dbb36dba475f23915c686c9c0573142caaeb5812ca10b636",
                "7a88b1ac357414486b71109c482bd2e0c417844061a925f04c93205e5ed9372d",
            ),
        ];
        for (i, (data, b3, sha)) in cases.iter().enumerate() {
            let path = dir.join(format!("f{i}"));
            std::fs::write(&path, data).unwrap();
            let files = vec![("recording", path.clone())];
            let got = checksums(files.clone(), ChecksumAlgorithm::Blake3).unwrap();
            assert_eq!(got[0].blake3.as_deref(), Some(*b3));
            assert_eq!(got[0].sha256, None);
            assert_eq!(got[0].bytes, data.len() as u64);
            let got = checksums(files, ChecksumAlgorithm::Sha256).unwrap();
            assert_eq!(got[0].sha256.as_deref(), Some(*sha));
            assert_eq!(got[0].blake3, None);
        }
        let e = checksums(
            vec![("p2vm", dir.join("missing"))],
            ChecksumAlgorithm::Blake3,
        )
        .unwrap_err()
        .full_text();
        assert!(e.contains("missing"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
