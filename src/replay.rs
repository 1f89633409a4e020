//! Replay: recorded SAPHIRA frames through the real-time core (DESIGN.md §1 item 4, §5).
//!
//! The frames of one exposure are streamed block by block through the same [`Core`] that
//! `simulate` runs in closed loop. For each DIT the core recomputes the estimators, the state
//! machine and the commands; the recorded OPDC row of the same `TIME` (when the exposure has one)
//! gives the commands the real-time computer actually sent, from which the pseudo-open-loop
//! phase is rebuilt ([`crate::analysis::pol`], Eq. "eq:atm"). What to do with each DIT —
//! tables, spectra, visibilities — is the [`ReplayObserver`]'s business: this module holds no
//! per-DIT history, so its memory does not depend on the length of the exposure.
//!
//! The frames and their OPDC rows are read on a thread of their own, blocks ahead, and the
//! core's [`Estimator`] runs there on them (it depends on the frames only, [`Core::split`]); the
//! [`crate::rt::Controller`] and the POL run on the caller's thread; [`ThreadedObserver`] puts
//! an observer on a third, so that reading, the core and the products share the machine's cores.
//! The two halves give what `Core::step` gives, bit for bit.
//!
//! OPDC rows are matched to frames by `TIME` (within a quarter of the frame period); a frame
//! without a row has no recorded commands (its POL is NaN until five new rows have refilled the
//! piezo history). Gaps in `TIME` (a step longer than 1.5× the median, DESIGN.md §7) are flagged
//! and make the POL re-anchor its fringe order with the group delay.
//!
//! The residual is the recorded loop's ([`crate::analysis::set_point`]: the recorded `STEPS`
//! modulation, science frames as its runs), and the POL's fringe order is decided with later
//! DITs ([`crate::analysis::pol`]): both come
//! [`POL_LOOKAHEAD`](crate::analysis::pol::POL_LOOKAHEAD) DITs after their input, so the DITs
//! wait, written once into batches of 256 (`Pending`, with their fluxes), are completed there,
//! and reach the observer a whole batch at a time ([`ReplayObserver::dits`]) that many DITs
//! after the core stepped through them, in order; the last ones at the end of the exposure.

use crate::analysis::pol::{ActuatorPhaseModel, PolInput, PolOutput, PolReconstructor};
use crate::analysis::set_point::{
    SetPointCounts, SetPointInput, SetPointOutput, SetPointSource, SetPointTracker,
};
use crate::config::CoreConfig;
use crate::geometry::{pistons_to_opd, N_BASE, N_TEL};
use crate::instrument::Instrument;
use crate::io::recording::{decode_steps, FrameBlock, IoError, Opdc, Recording};
use crate::prefetch::prefetch;
use crate::rt::estimators::{is_left_out, Estimates, Estimator};
use crate::rt::{Core, CoreError, CoreState, Telemetry, TrackState};
use num_complex::Complex64;
use std::f64::consts::PI;

/// Frames read per block.
pub const BLOCK_FRAMES: usize = 1024;

/// Blocks read ahead of the core (each [`BLOCK_FRAMES`] frames with their estimates), for the
/// same reason as `HANDOFFS_IN_FLIGHT`.
const READ_AHEAD: usize = 4;

/// Errors of a replay.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Reading the recording.
    #[error(transparent)]
    Io(#[from] IoError),
    /// The core refused the configuration, the instrument, the snapshot or a frame.
    #[error("{source}: {context}")]
    Core {
        /// Where.
        context: String,
        /// The core's error.
        source: CoreError,
    },
    /// The recording does not fit the calibration.
    #[error("{0}")]
    Mismatch(String),
    /// An observer failed (writing a product).
    #[error("{0}")]
    Observer(String),
}

/// What a replay needs besides the recording.
#[derive(Debug, Clone)]
pub struct ReplaySetup {
    /// The core's configuration (rate, piezo taps, PD model...).
    pub config: CoreConfig,
    /// The instrument (P2VM, dark, regions) the frames are reduced with.
    pub instrument: Instrument,
    /// Start from this snapshot instead of a fresh core (e.g. the simulator's state at the first
    /// recorded frame, `--initial-state`).
    pub initial_state: Option<CoreState>,
    /// Replay only the first frames (`None`: all).
    pub frames: Option<usize>,
    /// Piezo taps (rad/V) of the POL reconstruction when they differ from the core's
    /// (`None`: the core's `config.piezo.taps`).
    pub pol_taps: Option<[[f64; crate::config::PIEZO_TAPS]; N_TEL]>,
}

/// One recorded OPDC row, in double precision.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RecordedRow {
    /// `STATE`.
    pub state: Option<i32>,
    /// `OPD` (rad).
    pub opd: Option<[f64; N_BASE]>,
    /// `PIEZO_DL_OFFSET` (V).
    pub piezo_volts: Option<[f64; N_TEL]>,
    /// `VLTI_DL_OFFSET` (m).
    pub dl_m: Option<[f64; N_TEL]>,
    /// `KALMAN_OPD` (rad).
    pub kalman_opd: Option<[f64; N_BASE]>,
    /// `KALMAN_PIEZO` (rad).
    pub kalman_piezo: Option<[f64; N_TEL]>,
    /// `STEPS` decoded (rad per beam, in [0, 2π)).
    pub steps: Option<[f64; N_TEL]>,
    /// `BASELINE_STATE`.
    pub baseline_state: Option<i32>,
    /// `SIM_U_PIEZO` (rad; simulated recordings only).
    pub sim_u_piezo: Option<[f64; N_TEL]>,
    /// `SIM_DL` (m; simulated recordings only).
    pub sim_dl: Option<[f64; N_TEL]>,
}

/// Everything known about one replayed DIT.
#[derive(Debug, Clone, Copy)]
pub struct DitRecord<'a> {
    /// Index of the frame in the exposure.
    pub index: usize,
    /// `TIME` (µs since `ESO PCR ACQ START`).
    pub time_us: i64,
    /// What the core recomputed.
    pub telemetry: &'a Telemetry,
    /// The recorded OPDC row of this frame, if any.
    pub recorded: Option<&'a RecordedRow>,
    /// Pseudo-open-loop phase (rad; NaN where unavailable).
    pub pol: &'a PolOutput,
    /// Residual phase against the recorded loop's set point (rad, wrapped;
    /// [`crate::analysis::set_point`]): NaN outside a tracking stretch, e.g. where the DIT has
    /// no coherent flux on the baseline (every pixel of its outputs excluded).
    pub residual: [f64; N_BASE],
    /// Science frame (0, 1, 2… in order): a run of DITs with one recorded `STEPS` pattern, or
    /// the DIT rule where `STEPS` says nothing usable.
    pub science_frame: u64,
    /// The set point's modulation (rad per beam): the recorded pattern, or the re-run core's.
    pub set_point_u_mod: [f64; N_TEL],
    /// Where `science_frame` and `set_point_u_mod` come from.
    pub set_point: SetPointSource,
    /// The group-delay controller moved this baseline by a multiple of 2π this DIT.
    pub gd_jump: [bool; N_BASE],
    /// A gap in TIME precedes this frame.
    pub after_gap: bool,
    /// Coherent fluxes Γ' per baseline and (channel, pol), index `b·nk + k`.
    pub coherent_flux: &'a [Complex64],
    /// Fluxes per telescope and (channel, pol), index `t·nk + k`.
    pub channel_flux: &'a [f64],
}

impl DitRecord<'_> {
    /// The re-run core tracks baseline `b` this DIT (TRACKING, weight > 0).
    pub fn tracked(&self, b: usize) -> bool {
        self.telemetry.state == TrackState::Tracking && self.telemetry.weights[b] > 0.0
    }

    /// This DIT as the residual tables take it, in µm of OPD at `lambda0_um`.
    pub fn residual_sample(&self, lambda0_um: f64) -> crate::analysis::residuals::DitSample {
        let um = lambda0_um / (2.0 * PI);
        let tm = self.telemetry;
        crate::analysis::residuals::DitSample {
            res_um: self.residual.map(|r| r * um),
            pol_um: self.pol.pol.map(|p| p * um),
            snr: tm.snr,
            var_phi: tm.var_phi,
            tracked: std::array::from_fn(|b| self.tracked(b)),
            lost: tm.lost,
            gd_jump: self.gd_jump,
            order_changed: self.pol.order_changed,
        }
    }
}

/// Receives the replayed DITs in order.
pub trait ReplayObserver {
    /// One DIT.
    ///
    /// # Errors
    /// A message saying what could not be done (it stops the replay).
    fn dit(&mut self, d: &DitRecord) -> Result<(), String>;

    /// A batch of consecutive DITs, complete; the batch is left empty (its storage may be
    /// exchanged for other storage). [`run`] hands its DITs over this way: an observer that
    /// moves them elsewhere (a thread of its own, [`ThreadedObserver`]) takes the whole batch
    /// without copying it. The default gives each DIT to [`ReplayObserver::dit`].
    ///
    /// # Errors
    /// As [`ReplayObserver::dit`].
    fn dits(&mut self, batch: &mut DitBatch) -> Result<(), String> {
        for d in batch.records() {
            self.dit(&d)?;
        }
        batch.clear();
        Ok(())
    }
}

/// Consecutive DITs with their own storage ([`ReplayObserver::dits`]).
#[derive(Default)]
pub struct DitBatch {
    dits: Vec<OwnedDit>,
    coherent: Vec<Complex64>,
    channel: Vec<f64>,
}

impl DitBatch {
    /// The DITs, in order.
    pub fn records(&self) -> impl Iterator<Item = DitRecord<'_>> {
        let n = self.dits.len().max(1);
        let (nc, nf) = (self.coherent.len() / n, self.channel.len() / n);
        self.dits.iter().enumerate().map(move |(i, d)| {
            // Written by the replay's core: a later DIT's lines asked for now (see `run`).
            let k = i + PREFETCH_DITS;
            if let Some(later) = self.dits.get(k) {
                prefetch(std::slice::from_ref(later));
                prefetch(self.coherent.get(k * nc..(k + 1) * nc).unwrap_or_default());
                prefetch(self.channel.get(k * nf..(k + 1) * nf).unwrap_or_default());
            }
            d.record(
                &self.coherent[i * nc..(i + 1) * nc],
                &self.channel[i * nf..(i + 1) * nf],
            )
        })
    }

    /// DITs in the batch.
    pub fn len(&self) -> usize {
        self.dits.len()
    }

    /// No DIT in the batch.
    pub fn is_empty(&self) -> bool {
        self.dits.is_empty()
    }

    /// Empty the batch, keeping its storage.
    pub fn clear(&mut self) {
        self.dits.clear();
        self.coherent.clear();
        self.channel.clear();
    }
}

/// What the replay saw, for the summary.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ReplayStats {
    /// Frames replayed.
    pub n_frames: usize,
    /// Frames with a recorded OPDC row.
    pub n_with_opdc: usize,
    /// Rows of the recording's OPDC table.
    pub n_opdc_rows: usize,
    /// An OPDC row belongs to the frame whose TIME is within this many µs of its own (a
    /// quarter of the frame period).
    pub opdc_tolerance_us: i64,
    /// OPDC columns present.
    pub opdc_columns: Vec<String>,
    /// Gaps in TIME: (frame index after the gap, gap length in µs).
    pub gaps: Vec<(usize, i64)>,
    /// Whether POL could be computed (the recording has `PIEZO_DL_OFFSET`).
    pub pol_available: bool,
    /// Largest |recomputed − recorded| piezo command in rad, against `SIM_U_PIEZO` (double
    /// precision, simulated files).
    pub max_command_diff_sim_rad: Option<f64>,
    /// Largest |recomputed − recorded| piezo command in V against `PIEZO_DL_OFFSET` (float32).
    pub max_command_diff_volts: Option<f64>,
    /// Largest |recomputed − recorded| delay-line offset (m) against `VLTI_DL_OFFSET`.
    pub max_dl_diff_m: Option<f64>,
    /// Frames where the recomputed `STATE` differs from the recorded one.
    pub state_mismatches: usize,
    /// Pixels excluded (NaN, saturated, bad), summed over the frames.
    pub excluded_pixels: u64,
    /// Frames with at least one excluded pixel beyond the static bad pixels.
    pub frames_with_excluded_pixels: usize,
    /// Anchorings of the POL fringe order of a new stretch after the first one, per baseline.
    pub pol_reanchors: [u32; N_BASE],
    /// Corrections of the POL fringe order within a stretch, per baseline.
    pub pol_order_changes: [u32; N_BASE],
    /// DITs without a POL per baseline, by cause.
    pub pol_missing: [crate::analysis::pol::PolMissing; N_BASE],
    /// What the science frames and the residual's set point were made of.
    pub set_point: SetPointCounts,
    /// DITs per state (IDLE, SEARCHING, TRACKING) as recomputed.
    pub state_counts: [usize; 3],
}

/// Check that the calibration's instrument describes the recording's detector.
///
/// # Errors
/// [`ReplayError::Mismatch`] naming what differs (wavelengths, polarization, regions, pixels).
pub fn check_instrument(rec: &dyn Recording, inst: &Instrument) -> Result<(), ReplayError> {
    let layout = rec.layout();
    let src = rec.source();
    if layout.polarization != inst.polarization {
        return Err(ReplayError::Mismatch(format!(
            "{src}: polarization {:?}, the P2VM is {:?}",
            layout.polarization, inst.polarization
        )));
    }
    if layout.wavelengths_m.len() != inst.wavelengths_m.len() {
        return Err(ReplayError::Mismatch(format!(
            "{src}: {} spectral channels, the P2VM has {}",
            layout.wavelengths_m.len(),
            inst.wavelengths_m.len()
        )));
    }
    for (j, (a, b)) in layout
        .wavelengths_m
        .iter()
        .zip(&inst.wavelengths_m)
        .enumerate()
    {
        // Recordings without OI_WAVELENGTH carry NaN: the P2VM's wavelengths are then used.
        if a.is_finite() && (a - b).abs() > 1e-3 * b.abs() {
            return Err(ReplayError::Mismatch(format!(
                "{src}: OI_WAVELENGTH channel {j} is {:.4} µm, the P2VM's {:.4} µm",
                a * 1e6,
                b * 1e6
            )));
        }
    }
    if layout.nx != inst.nx {
        return Err(ReplayError::Mismatch(format!(
            "{src}: {} pixels per output, the P2VM/dark {}",
            layout.nx, inst.nx
        )));
    }
    let outputs = layout
        .outputs()
        .map_err(|e| ReplayError::Mismatch(format!("{src}: IMAGING_DETECTOR_FT: {e}")))?;
    if outputs != inst.regions {
        let first = outputs
            .iter()
            .zip(&inst.regions)
            .position(|(a, b)| a != b)
            .unwrap_or(0);
        return Err(ReplayError::Mismatch(format!(
            "{src}: IMAGING_DETECTOR_FT region {} is {:?}, the P2VM's is {:?}",
            first + 1,
            outputs.get(first),
            inst.regions.get(first)
        )));
    }
    Ok(())
}

/// Streams the OPDC rows in blocks and matches them to frame times.
struct OpdcCursor {
    total: usize,
    block: Opdc,
    block_start: usize,
    next: usize,
    tolerance_us: i64,
}

impl OpdcCursor {
    fn new(rec: &mut dyn Recording, tolerance_us: i64) -> Result<OpdcCursor, IoError> {
        Ok(OpdcCursor {
            total: rec.opdc_len()?,
            block: Opdc::default(),
            block_start: 0,
            next: 0,
            tolerance_us,
        })
    }

    /// The row whose TIME matches `t` (µs), if any.
    fn row_at(&mut self, rec: &mut dyn Recording, t: i64) -> Result<Option<RecordedRow>, IoError> {
        loop {
            if self.next >= self.total {
                return Ok(None);
            }
            if self.next >= self.block_start + self.block.len() {
                self.block_start = self.next;
                self.block = rec.read_opdc(self.next, BLOCK_FRAMES)?.unwrap_or_default();
                if self.block.is_empty() {
                    self.total = self.next;
                    return Ok(None);
                }
            }
            let i = self.next - self.block_start;
            let rt = self.block.time_us[i];
            if rt < t - self.tolerance_us {
                self.next += 1;
                continue;
            }
            if rt > t + self.tolerance_us {
                return Ok(None);
            }
            self.next += 1;
            return Ok(Some(row(&self.block, i)));
        }
    }
}

fn row(o: &Opdc, i: usize) -> RecordedRow {
    fn f<const N: usize>(c: &Option<Vec<[f32; N]>>, i: usize) -> Option<[f64; N]> {
        c.as_ref().map(|v| v[i].map(|x| x as f64))
    }
    RecordedRow {
        state: o.state.as_ref().map(|v| v[i]),
        opd: f(&o.opd, i),
        piezo_volts: f(&o.piezo_dl_offset, i),
        dl_m: f(&o.vlti_dl_offset, i),
        kalman_opd: f(&o.kalman_opd, i),
        kalman_piezo: f(&o.kalman_piezo, i),
        steps: o.steps.as_ref().map(|v| decode_steps(v[i])),
        baseline_state: o.baseline_state.as_ref().map(|v| v[i]),
        sim_u_piezo: o.sim_u_piezo.as_ref().map(|v| v[i]),
        sim_dl: o.sim_dl.as_ref().map(|v| v[i]),
    }
}

/// A block of frames with the OPDC row of each frame (`None`: no row at that TIME) and their
/// estimates, with the coherent and channel fluxes of each frame flattened (`nc`, `nf` values
/// per frame).
#[derive(Default)]
struct ReadBlock {
    frames: FrameBlock,
    rows: Vec<Option<RecordedRow>>,
    estimates: Vec<Estimates>,
    coherent: Vec<Complex64>,
    channel: Vec<f64>,
}

impl ReadBlock {
    /// Runs the estimators on the first `got` frames.
    fn estimate(
        &mut self,
        estimator: &mut Estimator,
        got: usize,
        npix: usize,
        first_index: usize,
        src: &str,
    ) -> Result<(), ReplayError> {
        self.estimates.clear();
        self.coherent.clear();
        self.channel.clear();
        for i in 0..got {
            let est = estimator
                .estimate(self.frames.frame(i, npix))
                .map_err(|source| ReplayError::Core {
                    context: format!("{src}: frame {}", first_index + i),
                    source,
                })?;
            self.estimates.push(est);
            self.coherent.extend_from_slice(estimator.coherent_flux());
            self.channel.extend_from_slice(estimator.channel_flux());
        }
        Ok(())
    }
}

/// The reader thread: sends block after block of frames `0..n` (the first one, `first` with
/// `first_len` frames, already read), each with its matched OPDC rows and its estimates (the
/// estimators depend on the frames only, so they run here, blocks ahead of the controllers),
/// until the end, an error, or the replay stops listening.
#[allow(clippy::too_many_arguments)]
fn read_ahead(
    rec: &mut dyn Recording,
    estimator: &mut Estimator,
    first: ReadBlock,
    first_len: usize,
    n: usize,
    cursor: &mut OpdcCursor,
    tx: &std::sync::mpsc::SyncSender<Result<ReadBlock, ReplayError>>,
    back: &std::sync::mpsc::Receiver<ReadBlock>,
) {
    let src = rec.source();
    let npix = rec.layout().npix();
    let mut start = 0;
    let mut pending = Some((first_len, first));
    while start < n {
        let (got, mut b) = match pending.take() {
            Some(p) => p,
            None => {
                let mut b = back.try_recv().unwrap_or_default();
                match rec.read_frames(start, BLOCK_FRAMES.min(n - start), &mut b.frames) {
                    Ok(got) => (got, b),
                    Err(e) => {
                        let _ = tx.send(Err(e.into()));
                        return;
                    }
                }
            }
        };
        b.rows.clear();
        for &t in &b.frames.time_us[..got] {
            match cursor.row_at(rec, t) {
                Ok(r) => b.rows.push(r),
                Err(e) => {
                    let _ = tx.send(Err(e.into()));
                    return;
                }
            }
        }
        if let Err(e) = b.estimate(estimator, got, npix, start, &src) {
            let _ = tx.send(Err(e));
            return;
        }
        if tx.send(Ok(b)).is_err() || got == 0 {
            return;
        }
        start += got;
    }
}

fn max_abs(acc: &mut Option<f64>, a: &[f64], b: &[f64]) {
    let d = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    *acc = Some(acc.map_or(d, |m: f64| m.max(d)));
}

/// Replay an exposure through the core. `progress(done, total)` is called every block.
///
/// # Errors
/// Reading errors, a calibration that does not fit the recording, a snapshot that does not fit
/// the core, an observer's error.
pub fn run(
    rec: &mut dyn Recording,
    setup: ReplaySetup,
    observer: &mut dyn ReplayObserver,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ReplayStats, ReplayError> {
    check_instrument(rec, &setup.instrument)?;
    let src = rec.source();
    let core_err = |context: String| move |source: CoreError| ReplayError::Core { context, source };
    let mut core = Core::new(setup.config.clone(), &setup.instrument)
        .map_err(core_err(format!("{src}: setting up the core")))?;
    match setup.initial_state {
        Some(state) => core
            .restore(state)
            .map_err(core_err(format!("{src}: initial state")))?,
        None => core.start(),
    }
    let (mut estimator, mut controller) = core.split();
    let cfg = setup.config;
    let mut pol = PolReconstructor::new(
        ActuatorPhaseModel {
            piezo_taps: setup.pol_taps.unwrap_or(cfg.piezo.taps),
            dl_delay: cfg.offload.delay_dit,
            lambda0_um: cfg.lambda0_um,
        },
        controller.r_factor(),
        cfg.snr_gd,
        cfg.averaging.group_delay,
    );

    let mut set_point = SetPointTracker::new(cfg.modulation.science_dit_s, cfg.rate_hz);
    let n = setup
        .frames
        .map_or(rec.n_frames(), |f| f.min(rec.n_frames()));
    let mut stats = ReplayStats {
        n_frames: n,
        ..ReplayStats::default()
    };
    // The frame period: the median TIME step of the first block (a whole-exposure median
    // would need every time in memory).
    let mut block = FrameBlock::default();
    // This first block is also the first one replayed (not read twice).
    let preread = rec.read_frames(0, BLOCK_FRAMES.min(n), &mut block)?;
    let median_step = {
        let mut s: Vec<i64> = block.time_us.windows(2).map(|w| w[1] - w[0]).collect();
        s.sort_unstable();
        s.get(s.len() / 2).copied().unwrap_or(1100).max(1)
    };
    let mut cursor = OpdcCursor::new(rec, (median_step / 4).max(1))?;
    stats.n_opdc_rows = cursor.total;
    stats.opdc_tolerance_us = cursor.tolerance_us;
    if cursor.total > 0 {
        let first = rec.read_opdc(0, 1)?.unwrap_or_default();
        stats.opdc_columns = first
            .columns_present()
            .iter()
            .map(|s| s.to_string())
            .collect();
    }
    stats.pol_available = stats.opdc_columns.iter().any(|c| c == "PIEZO_DL_OFFSET");
    let mut prev_time: Option<i64> = None;

    let mut prev_u_gd: Option<[f64; N_TEL]> = None;
    let static_bad = setup.instrument.bad_pixels.iter().filter(|b| **b).count() as u32;
    // Frames and their OPDC rows are read (and matched) on a thread of their own, a block
    // ahead of the core; blocks come back to be refilled.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<ReadBlock, ReplayError>>(READ_AHEAD);
    let (back_tx, back_rx) = std::sync::mpsc::channel::<ReadBlock>();
    let first = ReadBlock {
        frames: block,
        ..ReadBlock::default()
    };
    let (nc, nf) = (
        estimator.coherent_flux().len(),
        estimator.channel_flux().len(),
    );
    let mut pending = Pending::new(nc, nf);
    std::thread::scope(|scope| -> Result<(), ReplayError> {
        // Owned by this closure, so that an early return drops it and unblocks the reader
        // (the scope waits for the reader before returning).
        let rx = rx;
        scope.spawn(move || {
            read_ahead(
                rec,
                &mut estimator,
                first,
                preread,
                n,
                &mut cursor,
                &tx,
                &back_rx,
            )
        });
        let mut start = 0;
        while start < n {
            let Ok(got) = rx.recv() else {
                return Err(ReplayError::Mismatch(format!(
                    "{src}: the reader stopped at frame {start} of {n}"
                )));
            };
            let got = got?;
            let count = got.frames.len();
            if count == 0 {
                return Err(ReplayError::Mismatch(format!(
                    "{src}: frames end at {start}, the exposure says {n}"
                )));
            }
            for i in 0..count {
                // The block was written by the reader's core: ask for a later DIT's lines
                // now, so that they have arrived when that DIT is taken (measured: the
                // controller otherwise waits on them, a third of its time).
                if i + PREFETCH_DITS < count {
                    let k = i + PREFETCH_DITS;
                    prefetch(std::slice::from_ref(&got.estimates[k]));
                    prefetch(std::slice::from_ref(&got.rows[k]));
                    prefetch(&got.coherent[k * nc..(k + 1) * nc]);
                    prefetch(&got.channel[k * nf..(k + 1) * nf]);
                }
                let index = start + i;
                let time_us = got.frames.time_us[i];
                let tm = controller.control(time_us as f64 * 1e-6, &got.estimates[i]);
                let recorded = got.rows[i];
                let after_gap =
                    prev_time.is_some_and(|p| (time_us - p) as f64 > 1.5 * median_step as f64);
                if after_gap {
                    stats
                        .gaps
                        .push((index, time_us - prev_time.unwrap_or(time_us)));
                }
                prev_time = Some(time_us);
                let pol_out = pol.push(&PolInput {
                    phi: tm.phi,
                    var_phi: tm.var_phi,
                    ref_phi: tm.ref_phi,
                    psi: tm.psi,
                    psi_valid: tm.psi_valid,
                    snr: tm.snr,
                    piezo_volts: recorded.and_then(|r| r.piezo_volts),
                    dl_m: recorded.and_then(|r| r.dl_m).unwrap_or([0.0; N_TEL]),
                    after_gap,
                    flux: tm.flux,
                });
                let coherent = &got.coherent[i * nc..(i + 1) * nc];
                let nk = nc / N_BASE;
                let tracking = tm.state == TrackState::Tracking;
                let set_point_out = set_point.push(&SetPointInput {
                    steps: recorded.and_then(|r| r.steps),
                    dit_rule_frame: tm.science_frame,
                    dit_rule_u_mod: tm.u_mod,
                    phi: tm.phi,
                    ref_phi: tm.ref_phi,
                    tracked: std::array::from_fn(|b| tracking && tm.weights[b] > 0.0),
                    // No coherent flux in any channel (every pixel of the baseline's outputs
                    // excluded: NaN, saturated): Φ = arg 0 = 0 measures nothing, and a
                    // residual from it would be a constant passed off as data.
                    measured: std::array::from_fn(|b| {
                        !coherent[b * nk..(b + 1) * nk]
                            .iter()
                            .all(|&g| is_left_out(g))
                    }),
                    recorded_state: recorded.and_then(|r| r.state),
                    recorded_baseline_state: recorded.and_then(|r| r.baseline_state),
                });
                let mut gd_jump = [false; N_BASE];
                if let Some(prev) = prev_u_gd {
                    let du: [f64; N_TEL] = std::array::from_fn(|t| tm.u_gd[t] - prev[t]);
                    let d = pistons_to_opd(&du);
                    for b in 0..N_BASE {
                        gd_jump[b] = d[b].abs() > PI;
                    }
                }
                prev_u_gd = Some(tm.u_gd);

                stats.state_counts[tm.state as usize] += 1;
                stats.excluded_pixels += tm.excluded_pixels as u64;
                if tm.excluded_pixels > static_bad * setup.instrument.nx as u32 {
                    stats.frames_with_excluded_pixels += 1;
                }
                if let Some(r) = &recorded {
                    stats.n_with_opdc += 1;
                    if let Some(u) = &r.sim_u_piezo {
                        max_abs(&mut stats.max_command_diff_sim_rad, &tm.u_piezo, u);
                    }
                    if let Some(v) = &r.piezo_volts {
                        max_abs(&mut stats.max_command_diff_volts, &tm.piezo_volts, v);
                    }
                    if let Some(d) = &r.dl_m {
                        max_abs(&mut stats.max_dl_diff_m, &tm.dl_m, d);
                    }
                    if r.state.is_some_and(|s| s != tm.state as i32) {
                        stats.state_mismatches += 1;
                    }
                }
                pending.push(
                    index,
                    time_us,
                    &tm,
                    recorded,
                    gd_jump,
                    after_gap,
                    coherent,
                    &got.channel[i * nf..(i + 1) * nf],
                );
                // The POL and the set point come `POL_LOOKAHEAD` DITs after their input, both.
                if let (Some(p), Some(sp)) = (pol_out, set_point_out) {
                    pending.emit(p, sp, observer)?;
                }
            }
            start += count;
            progress(start, n);
            // The reader may have stopped (end of the exposure): the block is then dropped.
            let _ = back_tx.send(got);
        }
        Ok(())
    })?;
    while let (Some(p), Some(sp)) = (pol.flush(), set_point.flush()) {
        pending.emit(p, sp, observer)?;
    }
    pending.finish(observer)?;
    stats.pol_reanchors = pol.reanchors();
    stats.pol_order_changes = pol.order_changes();
    stats.pol_missing = pol.missing();
    stats.set_point = set_point.counts();
    Ok(stats)
}

/// How many DITs ahead of the one taken [`run`] asks for a handed-over block's lines.
const PREFETCH_DITS: usize = 4;

/// DITs handed to the observer thread at a time: large enough that the channel costs nothing
/// per DIT, small enough (≈ 0.7 MB) to stay in cache.
const HANDOFF_DITS: usize = 256;

/// Batches of DITs queued for the observer thread. Replay runs five busy threads on two cores:
/// with two batches (2 ms of work) in flight, a thread that waited a scheduler slice for a
/// core stopped the others, and a core idled 12 % of the replay; six queued (with the one being
/// filled and the one being observed, about 5 MB) keep both busy through a slice.
const HANDOFFS_IN_FLIGHT: usize = 6;

/// A [`DitRecord`] with its own storage, for the hand-off between threads.
#[derive(Clone, Copy)]
struct OwnedDit {
    index: usize,
    time_us: i64,
    telemetry: Telemetry,
    recorded: Option<RecordedRow>,
    pol: PolOutput,
    residual: [f64; N_BASE],
    science_frame: u64,
    set_point_u_mod: [f64; N_TEL],
    set_point: SetPointSource,
    gd_jump: [bool; N_BASE],
    after_gap: bool,
}

impl OwnedDit {
    /// A DIT whose POL and set point are not known yet.
    fn waiting() -> OwnedDit {
        OwnedDit {
            index: 0,
            time_us: 0,
            telemetry: Telemetry::default(),
            recorded: None,
            pol: PolOutput {
                pol: [f64::NAN; N_BASE],
                actuator_phase: [f64::NAN; N_BASE],
                order_changed: [false; N_BASE],
            },
            residual: [f64::NAN; N_BASE],
            science_frame: 0,
            set_point_u_mod: [0.0; N_TEL],
            set_point: SetPointSource::DitRule,
            gd_jump: [false; N_BASE],
            after_gap: false,
        }
    }

    fn record<'a>(
        &'a self,
        coherent_flux: &'a [Complex64],
        channel_flux: &'a [f64],
    ) -> DitRecord<'a> {
        DitRecord {
            index: self.index,
            time_us: self.time_us,
            telemetry: &self.telemetry,
            recorded: self.recorded.as_ref(),
            pol: &self.pol,
            residual: self.residual,
            science_frame: self.science_frame,
            set_point_u_mod: self.set_point_u_mod,
            set_point: self.set_point,
            gd_jump: self.gd_jump,
            after_gap: self.after_gap,
            coherent_flux,
            channel_flux,
        }
    }
}

/// The DITs waiting for their POL and set point, which come [`POL_LOOKAHEAD`](crate::analysis::pol::POL_LOOKAHEAD) DITs after their
/// input: batches of [`HANDOFF_DITS`] DITs, each DIT written once into the newest batch and
/// completed in place when its POL comes; a batch whose DITs are all complete goes to the
/// observer whole ([`ReplayObserver::dits`]), so a [`ThreadedObserver`] takes it without a copy.
struct Pending {
    /// The batches being filled and completed, oldest first; `completed` DITs of the oldest
    /// have their POL.
    batches: std::collections::VecDeque<DitBatch>,
    completed: usize,
    /// Emptied batches, for reuse.
    spare: Vec<DitBatch>,
    nc: usize,
    nf: usize,
}

impl Pending {
    fn new(nc: usize, nf: usize) -> Pending {
        Pending {
            batches: std::collections::VecDeque::with_capacity(4),
            completed: 0,
            spare: vec![],
            nc,
            nf,
        }
    }

    /// The next DIT, into the newest batch (the fields its POL and set point fill stay as
    /// [`OwnedDit::waiting`] has them until then).
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        index: usize,
        time_us: i64,
        telemetry: &Telemetry,
        recorded: Option<RecordedRow>,
        gd_jump: [bool; N_BASE],
        after_gap: bool,
        coherent: &[Complex64],
        channel: &[f64],
    ) {
        if self
            .batches
            .back()
            .is_none_or(|b| b.dits.len() == HANDOFF_DITS)
        {
            let mut b = self.spare.pop().unwrap_or_default();
            b.dits.reserve(HANDOFF_DITS);
            b.coherent.reserve(HANDOFF_DITS * self.nc);
            b.channel.reserve(HANDOFF_DITS * self.nf);
            self.batches.push_back(b);
        }
        let b = self.batches.back_mut().expect("a batch");
        b.dits.push(OwnedDit {
            index,
            time_us,
            telemetry: *telemetry,
            recorded,
            gd_jump,
            after_gap,
            ..OwnedDit::waiting()
        });
        b.coherent.extend_from_slice(coherent);
        b.channel.extend_from_slice(channel);
    }

    /// The oldest DIT without its POL gets it and its set point; a batch complete and full
    /// goes to the observer.
    fn emit(
        &mut self,
        pol: PolOutput,
        set_point: SetPointOutput,
        observer: &mut dyn ReplayObserver,
    ) -> Result<(), ReplayError> {
        let Some(d) = self
            .batches
            .front_mut()
            .and_then(|b| b.dits.get_mut(self.completed))
        else {
            return Err(ReplayError::Mismatch(
                "POL output without a pending DIT (internal error)".into(),
            ));
        };
        d.pol = pol;
        d.residual = set_point.residual;
        d.science_frame = set_point.science_frame;
        d.set_point_u_mod = set_point.u_mod;
        d.set_point = set_point.source;
        self.completed += 1;
        if self.completed == HANDOFF_DITS {
            self.hand_over(observer)?;
        }
        Ok(())
    }

    /// The oldest batch, its DITs complete, to the observer.
    fn hand_over(&mut self, observer: &mut dyn ReplayObserver) -> Result<(), ReplayError> {
        let Some(mut b) = self.batches.pop_front() else {
            return Ok(());
        };
        debug_assert_eq!(self.completed, b.dits.len());
        self.completed = 0;
        let r = observer.dits(&mut b).map_err(ReplayError::Observer);
        b.clear();
        self.spare.push(b);
        r
    }

    /// After the last emit: the last, partial batch to the observer.
    fn finish(&mut self, observer: &mut dyn ReplayObserver) -> Result<(), ReplayError> {
        if self.batches.len() > 1
            || self
                .batches
                .front()
                .is_some_and(|b| b.dits.len() != self.completed)
        {
            return Err(ReplayError::Mismatch(
                "DITs left without a POL (internal error)".into(),
            ));
        }
        if self.completed > 0 {
            self.hand_over(observer)?;
        }
        Ok(())
    }
}

/// Runs an observer on a thread of its own, so that the products (tables, spectra,
/// visibilities) are computed while the core steps through the next frames on the caller's
/// thread: `run(rec, setup, &mut ThreadedObserver::spawn(products), ..)`, then
/// [`ThreadedObserver::finish`] gives the observer back. DITs cross in batches through a bounded
/// channel (`HANDOFFS_IN_FLIGHT` in flight) and the batches are recycled, so memory stays
/// constant.
///
/// An observer that fails stops the replay with its error at the next hand-off that finds it
/// gone; if the replay had already handed over everything (the failure was in the last batches
/// in flight), `run` succeeds and [`ThreadedObserver::finish`] returns the error. Callers must
/// therefore treat both results.
pub struct ThreadedObserver<O> {
    current: DitBatch,
    tx: Option<std::sync::mpsc::SyncSender<DitBatch>>,
    back: std::sync::mpsc::Receiver<DitBatch>,
    worker: Option<std::thread::JoinHandle<Result<O, String>>>,
}

impl<O: ReplayObserver + Send + 'static> ThreadedObserver<O> {
    /// Start the observer's thread.
    pub fn spawn(mut observer: O) -> ThreadedObserver<O> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<DitBatch>(HANDOFFS_IN_FLIGHT);
        let (back_tx, back) = std::sync::mpsc::channel::<DitBatch>();
        let worker = std::thread::spawn(move || -> Result<O, String> {
            for mut h in rx {
                for d in h.records() {
                    observer.dit(&d)?;
                }
                h.clear();
                // The replay may have finished already: a batch not taken back is just freed.
                let _ = back_tx.send(h);
            }
            Ok(observer)
        });
        ThreadedObserver {
            current: DitBatch::default(),
            tx: Some(tx),
            back,
            worker: Some(worker),
        }
    }

    fn send(&mut self) -> Result<(), String> {
        if self.current.dits.is_empty() {
            return Ok(());
        }
        let next = self.back.try_recv().unwrap_or_default();
        let full = std::mem::replace(&mut self.current, next);
        let sent = self.tx.as_ref().is_some_and(|tx| tx.send(full).is_ok());
        if sent {
            Ok(())
        } else {
            // The observer stopped: its error says why.
            Err(self
                .join()
                .err()
                .unwrap_or_else(|| "the observer stopped".into()))
        }
    }

    fn join(&mut self) -> Result<O, String> {
        self.tx = None;
        match self.worker.take() {
            Some(w) => w
                .join()
                .map_err(|_| "the observer thread panicked".to_string())?,
            None => Err("the observer already stopped".into()),
        }
    }

    /// Hand over the last DITs, wait for the observer to take them all, and give it back.
    ///
    /// # Errors
    /// The observer's error, if it failed on some DIT.
    pub fn finish(mut self) -> Result<O, String> {
        self.send()?;
        self.join()
    }
}

impl<O> Drop for ThreadedObserver<O> {
    /// Dropped without [`ThreadedObserver::finish`] (the replay failed): the channel closes, the
    /// observer takes the DITs already handed over and is dropped on its thread, and this waits
    /// for it, so that nothing it owns (files being written) outlives the replay.
    fn drop(&mut self) {
        self.tx = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

impl<O: ReplayObserver + Send + 'static> ReplayObserver for ThreadedObserver<O> {
    fn dit(&mut self, d: &DitRecord) -> Result<(), String> {
        let h = &mut self.current;
        if h.dits.capacity() == 0 {
            h.dits.reserve(HANDOFF_DITS);
            h.coherent.reserve(HANDOFF_DITS * d.coherent_flux.len());
            h.channel.reserve(HANDOFF_DITS * d.channel_flux.len());
        }
        h.dits.push(OwnedDit {
            index: d.index,
            time_us: d.time_us,
            telemetry: *d.telemetry,
            recorded: d.recorded.copied(),
            pol: *d.pol,
            residual: d.residual,
            science_frame: d.science_frame,
            set_point_u_mod: d.set_point_u_mod,
            set_point: d.set_point,
            gd_jump: d.gd_jump,
            after_gap: d.after_gap,
        });
        h.coherent.extend_from_slice(d.coherent_flux);
        h.channel.extend_from_slice(d.channel_flux);
        if h.dits.len() == HANDOFF_DITS {
            self.send()?;
        }
        Ok(())
    }

    /// The whole batch to the observer's thread (after the DITs given one by one before it),
    /// its storage exchanged for the empty batch `current` holds (one the thread emptied): no
    /// DIT is copied, and no storage is dropped, so the batches in circulation stay the same
    /// ones (measured: taking a second batch back here and dropping `current` allocated a fresh
    /// 0.7 MB batch per hand-over, 1 065 of them for a 300 s exposure, each page faulted in anew).
    fn dits(&mut self, batch: &mut DitBatch) -> Result<(), String> {
        self.send()?;
        if batch.is_empty() {
            return Ok(());
        }
        std::mem::swap(&mut self.current, batch);
        self.send()
    }
}
