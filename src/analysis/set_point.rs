//! The recorded loop's set point: its science frames and the residual against it (DESIGN.md §10
//! "Analysis", Eq. "eq:seq").
//!
//! **Science frames.** Where the OPDC table has `STEPS`, row n's `STEPS` is the modulation the
//! loop commanded at DIT n: a science frame is a run of DITs with one recorded pattern, and the
//! pattern is the set point's modulation (as the ESO pipeline's TARGET_PHASE uses it). The re-run
//! core's own schedule (the DIT rule: frame k covers `[k, k+1)·DIT₂` from the acquisition start)
//! is used only where the recording says nothing usable, DIT by DIT:
//! - no row for the DIT, or no `STEPS` column (counted as *missing*);
//! - a word whose decoded pattern is not one of the four of Eq. "eq:seq" (*invalid*);
//! - a pattern held for one DIT only between two others (*flicker*: a science frame is never one
//!   DIT long; a word changing every DIT is no schedule). The first DIT of the exposure may be a
//!   frame's last.
//!
//! A single DIT without a usable word between two DITs of one pattern keeps that pattern
//! (*inherited*: a lost OPDC row does not end a science frame).
//!
//! - pattern 0 held for longer than two science DITs: `STEPS` holds no modulation there (it
//!   stopped, or the column is not filled), and the DITs after the first two science DITs of
//!   the run follow the DIT rule, set point included (*unmodulated*).
//!
//! Another pattern held for longer than two science DITs (the modulation stuck) is cut into
//! frames of two science DITs, each with the recorded pattern (counted as *long*). Frames are numbered 0, 1, 2… in the order they occur; a change between
//! the recorded patterns and the DIT rule starts a new frame.
//!
//! **Residual.** The recorded loop's set point is `Ref_Φ + M(u_GD + u_mod + u_search)`; `u_mod`
//! is the recorded pattern, `M u_GD` a multiple of 2π, and `u_search` (with any difference
//! between the recorded loop's reference vector and the re-run's) is not recorded but constant
//! while a baseline tracks. So, per baseline,
//!
//! `residual = wrap(Φ − Ref_Φ − M·u_mod − c)`, `c` the mean of `wrap(Φ − Ref_Φ − M·u_mod)`
//!
//! over the baseline's *tracking stretch*, taken on the circle (the mean of the values unwrapped
//! about a reference that follows the mean, `StretchMean`, with no trigonometry per DIT: the
//! circular mean for a scatter well below a radian, within tenths of a radian of it for the
//! widest ones): a run of DITs where the re-run core
//! tracks the baseline (TRACKING, weight > 0), its outputs measured something (not left out), the
//! recorded `STATE` and the baseline's `BASELINE_STATE` bit do not change, and the set point's
//! source (`STEPS` or the DIT rule) stays the same. The sum runs over the stretch's DITs up to
//! [`POL_LOOKAHEAD`] − 1 after the DIT (the whole stretch when it ends within them): outputs
//! come [`POL_LOOKAHEAD`] DITs after their input, as the POL's do, so the two are emitted
//! together. A DIT in no stretch, or in one of fewer than [`MIN_STRETCH_DITS`] DITs (whose own
//! mean would leave it no residual), has no residual (NaN). The residual includes the piezo's
//! transient after each pattern switch: it is OPD error the recorded loop had.

use crate::analysis::pol::POL_LOOKAHEAD;
use crate::geometry::{pistons_to_opd, wrap, N_BASE, N_TEL};
use crate::rt::gd::MODULATION_PATTERNS;
use std::collections::VecDeque;

/// A tracking stretch shorter than this has no residual.
pub const MIN_STRETCH_DITS: usize = 8;

impl Pending {
    const EMPTY: Pending = Pending {
        dit_rule_frame: 0,
        dit_rule_u_mod: [0.0; N_TEL],
        phi_ref: [0.0; N_BASE],
        usable: [false; N_BASE],
        recorded_state: None,
        recorded_baseline_state: None,
        class: Steps::Missing,
        source: SetPointSource::DitRule,
        pattern: None,
        x: [f64::NAN; N_BASE],
        stretch: [0; N_BASE],
    };
}

/// Where a DIT's set point modulation (and science frame) comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub enum SetPointSource {
    /// The recorded `STEPS` pattern.
    #[default]
    #[serde(rename = "STEPS")]
    Steps,
    /// The re-run core's DIT rule.
    #[serde(rename = "DIT rule")]
    DitRule,
}

impl SetPointSource {
    /// `"STEPS"` or `"DIT rule"`, as in the products.
    pub const fn as_str(self) -> &'static str {
        match self {
            SetPointSource::Steps => "STEPS",
            SetPointSource::DitRule => "DIT rule",
        }
    }
}

/// One DIT of input.
#[derive(Debug, Clone, Copy)]
pub struct SetPointInput {
    /// The recorded `STEPS` of this DIT, decoded (rad per beam); `None` without a row or column.
    pub steps: Option<[f64; N_TEL]>,
    /// The re-run core's science frame (DIT rule).
    pub dit_rule_frame: u64,
    /// The re-run core's modulation (rad per beam).
    pub dit_rule_u_mod: [f64; N_TEL],
    /// Φ (rad, wrapped).
    pub phi: [f64; N_BASE],
    /// Ref_Φ (rad).
    pub ref_phi: [f64; N_BASE],
    /// The re-run core tracks the baseline (TRACKING, weight > 0).
    pub tracked: [bool; N_BASE],
    /// The baseline's outputs measured something this DIT (not every pixel excluded).
    pub measured: [bool; N_BASE],
    /// The recorded `STATE` and `BASELINE_STATE` (either may be absent).
    pub recorded_state: Option<i32>,
    /// See `recorded_state`.
    pub recorded_baseline_state: Option<i32>,
}

/// One DIT of output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetPointOutput {
    /// Science frame (0, 1, 2… in order of occurrence).
    pub science_frame: u64,
    /// The set point's modulation (rad per beam).
    pub u_mod: [f64; N_TEL],
    /// Where it comes from.
    pub source: SetPointSource,
    /// The residual phase (rad, wrapped; NaN outside a tracking stretch).
    pub residual: [f64; N_BASE],
}

/// What the schedule was made of, for the summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct SetPointCounts {
    /// DITs whose set point is the recorded `STEPS` pattern.
    pub dits_steps: u64,
    /// DITs on the DIT rule.
    pub dits_dit_rule: u64,
    /// … of which without a `STEPS` value (no OPDC row, or no column).
    pub steps_missing: u64,
    /// … of which with a `STEPS` word that is not one of the four patterns.
    pub steps_invalid: u64,
    /// … of which a one-DIT pattern between two others.
    pub steps_flicker: u64,
    /// … of which pattern 0 held for longer than two science DITs (no modulation recorded
    /// there), after the first two.
    pub steps_unmodulated: u64,
    /// DITs without a usable word (no row, or none of the patterns) alone between two DITs of
    /// one pattern: they keep it (counted in `dits_steps`).
    pub steps_inherited: u64,
    /// Frames cut from a recorded pattern held for longer than two science DITs.
    pub long_frames_cut: u64,
    /// Science frames, and those on the recorded `STEPS`.
    pub frames: u64,
    /// See `frames`.
    pub frames_steps: u64,
}

/// The class of a DIT's `STEPS`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Steps {
    Pattern(usize),
    Missing,
    Invalid,
}

/// The pattern of Eq. "eq:seq" a decoded `STEPS` is: the one with the same phase on every
/// baseline, `M·u` mod 2π to 1e-6 rad (a piston common to the four beams changes no fringe, so
/// `[π, π, 0, 0]` is pattern 1 as `[π/2, π/2, −π/2, −π/2]` is).
pub fn pattern_of(steps: &[f64; N_TEL]) -> Option<usize> {
    let m = pistons_to_opd(steps);
    (0..MODULATION_PATTERNS.len())
        .find(|&k| (0..N_BASE).all(|b| wrap(m[b] - PATTERN_PHASES[k][b]).abs() < 1e-6))
}

/// `M·u` of the patterns of Eq. "eq:seq": `u_j − u_i` on baseline (i, j).
const PATTERN_PHASES: [[f64; N_BASE]; 4] = {
    let mut out = [[0.0; N_BASE]; 4];
    let mut k = 0;
    while k < 4 {
        let mut b = 0;
        while b < N_BASE {
            let (i, j) = crate::geometry::BASELINES[b];
            out[k][b] = MODULATION_PATTERNS[k][j] - MODULATION_PATTERNS[k][i];
            b += 1;
        }
        k += 1;
    }
    out
};

/// What the next DIT's stretches continue from: the previous finalized DIT's source, recorded
/// tags and stretches.
#[derive(Debug, Clone, Copy)]
struct Tags {
    source: SetPointSource,
    state: Option<i32>,
    baseline_state: Option<i32>,
    stretch: [u64; N_BASE],
}

/// The mean offset of a tracking stretch, without trigonometry per DIT: the mean of the values
/// unwrapped about a reference, which moves to the mean whenever the count reaches a power of
/// two (the values already in keep their sum, now 0 about the new reference), so that values
/// are unwrapped about a mean that is good to a fraction of their scatter after a few DITs.
/// For a scatter well below a radian it equals the circular mean (`arg Σ e^{ix}`) closely; for
/// a large one (short, faint stretches: a mean resultant length of 0.2–0.6) the two differ by
/// up to tenths of a radian, as any two estimators of the centre of a wide distribution do.
#[derive(Debug, Clone, Copy)]
struct StretchMean {
    id: u64,
    reference: f64,
    sum: f64,
    count: u32,
}

impl StretchMean {
    const NONE: StretchMean = StretchMean {
        id: 0,
        reference: 0.0,
        sum: 0.0,
        count: 0,
    };

    fn new(id: u64, x: f64) -> Self {
        StretchMean {
            id,
            reference: x,
            sum: 0.0,
            count: 1,
        }
    }

    fn add(&mut self, x: f64) {
        self.sum += wrap(x - self.reference);
        self.count += 1;
        if self.count.is_power_of_two() {
            self.reference = self.mean();
            self.sum = 0.0;
        }
    }

    fn mean(&self) -> f64 {
        self.reference + self.sum / f64::from(self.count)
    }
}

/// Slots of the tracker's ring.
const RING: usize = (POL_LOOKAHEAD + 2).next_power_of_two();

#[derive(Debug, Clone, Copy)]
struct Pending {
    /// What the DIT's input says that is needed after it: the DIT rule's frame and modulation,
    /// `Φ − Ref_Φ`, whether the baseline is tracked and measured, the recorded tags.
    dit_rule_frame: u64,
    dit_rule_u_mod: [f64; N_TEL],
    phi_ref: [f64; N_BASE],
    usable: [bool; N_BASE],
    recorded_state: Option<i32>,
    recorded_baseline_state: Option<i32>,
    class: Steps,
    source: SetPointSource,
    /// The recorded pattern of the set point (`None`: the DIT rule's).
    pattern: Option<usize>,
    /// Per baseline: `Φ − Ref_Φ − M u_mod` wrapped, and the stretch (0: none).
    x: [f64; N_BASE],
    stretch: [u64; N_BASE],
}

/// The streaming schedule and residual of one exposure (module documentation).
#[derive(Debug, Clone)]
pub struct SetPointTracker {
    /// Science frame length by the DIT rule (DITs).
    frame_dits: u64,
    /// The DITs between their input and output, by DIT index modulo its length (a power of
    /// two above `POL_LOOKAHEAD`); `output` is the next to give out.
    ring: Vec<Pending>,
    output: usize,
    /// The last `STEPS` decoded and its class (most DITs repeat the previous one's).
    last_steps: Option<([f64; N_TEL], Steps)>,
    /// DITs pushed; DITs of `ring` already finalized (class, stretch).
    pushed: usize,
    finalized: usize,
    /// The previous finalized DIT's raw class, source and recorded tags, and the DITs of the
    /// run of its class so far.
    prev_class: Option<Steps>,
    run_pattern: Option<usize>,
    run_len: u64,
    prev: Option<Tags>,
    /// The means of the stretches in the ring, per baseline: the closed ones, and the one the
    /// last finalized DIT may continue (id 0: none yet); the next stretch number.
    stretches: Vec<VecDeque<StretchMean>>,
    open: [StretchMean; N_BASE],
    next_stretch: u64,
    /// Output side.
    frame: Option<u64>,
    frame_len: u64,
    last_out: Option<(SetPointSource, usize, u64)>,
    counts: SetPointCounts,
}

impl SetPointTracker {
    /// A tracker for an exposure whose science frames last `science_dit_s` at `rate_hz`.
    pub fn new(science_dit_s: f64, rate_hz: f64) -> Self {
        let frame_dits = (science_dit_s * rate_hz).round();
        SetPointTracker {
            frame_dits: if frame_dits.is_finite() && frame_dits >= 1.0 {
                frame_dits as u64
            } else {
                1
            },
            ring: vec![Pending::EMPTY; RING],
            output: 0,
            last_steps: None,
            pushed: 0,
            finalized: 0,
            prev_class: None,
            run_pattern: None,
            run_len: 0,
            prev: None,
            stretches: vec![VecDeque::with_capacity(8); N_BASE],
            open: [StretchMean::NONE; N_BASE],
            next_stretch: 1,
            frame: None,
            frame_len: 0,
            last_out: None,
            counts: SetPointCounts::default(),
        }
    }

    /// The counts so far.
    pub fn counts(&self) -> SetPointCounts {
        self.counts
    }

    /// The next DIT; returns the output of the DIT pushed [`POL_LOOKAHEAD`] DITs before it.
    pub fn push(&mut self, input: &SetPointInput) -> Option<SetPointOutput> {
        let class = match input.steps {
            None => Steps::Missing,
            Some(s) => match self.last_steps {
                Some((last, class)) if last == s => class,
                _ => {
                    let class = pattern_of(&s).map_or(Steps::Invalid, Steps::Pattern);
                    self.last_steps = Some((s, class));
                    class
                }
            },
        };
        let p = &mut self.ring[self.pushed & (RING - 1)];
        p.dit_rule_frame = input.dit_rule_frame;
        p.dit_rule_u_mod = input.dit_rule_u_mod;
        p.phi_ref = std::array::from_fn(|b| input.phi[b] - input.ref_phi[b]);
        p.usable = std::array::from_fn(|b| input.tracked[b] && input.measured[b]);
        p.recorded_state = input.recorded_state;
        p.recorded_baseline_state = input.recorded_baseline_state;
        p.class = class;
        p.stretch = [0; N_BASE];
        self.pushed += 1;
        // The DIT before this one can now be classified: its neighbours are known.
        if self.pushed >= 2 {
            self.finalize(Some(class));
        }
        (self.pushed > POL_LOOKAHEAD).then(|| self.output_next())
    }

    /// After the last DIT: the next output not yet given, until none is left.
    pub fn flush(&mut self) -> Option<SetPointOutput> {
        if self.finalized < self.pushed {
            self.finalize(None);
        }
        (self.output < self.pushed).then(|| self.output_next())
    }

    /// Classifies the oldest DIT not yet finalized, knowing the class of the DIT after it.
    fn finalize(&mut self, next: Option<Steps>) {
        let i = self.finalized & (RING - 1);
        self.finalized += 1;
        let prev_class = self.prev_class;
        let prev = self.prev;
        let p = &mut self.ring[i];
        self.prev_class = Some(p.class);
        // A single DIT without a usable word between two of one pattern keeps that pattern: a
        // lost OPDC row does not end a science frame.
        let inherited = match (prev_class, p.class, next) {
            (Some(Steps::Pattern(k)), Steps::Missing | Steps::Invalid, Some(Steps::Pattern(l)))
                if k == l =>
            {
                Some(k)
            }
            _ => None,
        };
        let pattern = match p.class {
            Steps::Pattern(k) => Some(k),
            _ => inherited,
        };
        self.run_len = if pattern.is_some() && pattern == self.run_pattern {
            self.run_len + 1
        } else {
            1
        };
        self.run_pattern = pattern;
        let pattern = match (p.class, pattern) {
            _ if inherited.is_some() => {
                self.counts.steps_inherited += 1;
                inherited
            }
            (_, Some(0)) if self.run_len > 2 * self.frame_dits => {
                // Pattern 0 held beyond two science DITs: `STEPS` holds no modulation there.
                self.counts.steps_unmodulated += 1;
                None
            }
            (Steps::Pattern(k), _) => {
                let flicker = prev_class.is_some_and(|c| c != p.class)
                    && next.is_some_and(|c| c != Steps::Pattern(k));
                if flicker {
                    self.counts.steps_flicker += 1;
                    None
                } else {
                    Some(k)
                }
            }
            (Steps::Missing, _) => {
                self.counts.steps_missing += 1;
                None
            }
            (Steps::Invalid, _) => {
                self.counts.steps_invalid += 1;
                None
            }
        };
        let source = match pattern {
            Some(_) => SetPointSource::Steps,
            None => SetPointSource::DitRule,
        };
        p.source = source;
        p.pattern = pattern;
        match source {
            SetPointSource::Steps => self.counts.dits_steps += 1,
            SetPointSource::DitRule => self.counts.dits_dit_rule += 1,
        }
        let u_mod = pattern.map_or(p.dit_rule_u_mod, |k| MODULATION_PATTERNS[k]);
        let m = pistons_to_opd(&u_mod);
        // What ends every stretch (another source, another recorded STATE), and the baselines
        // whose recorded BASELINE_STATE bit changed (all of them when it appears or goes).
        let (same_dit, bits_changed) = match prev {
            Some(q) => (
                q.source == source && q.state == p.recorded_state,
                match (q.baseline_state, p.recorded_baseline_state) {
                    (Some(a), Some(c)) => (a ^ c) >> 4,
                    (None, None) => 0,
                    _ => -1,
                },
            ),
            None => (false, -1),
        };
        let prev_stretch = prev.map(|q| q.stretch);
        for b in 0..N_BASE {
            let x = wrap(p.phi_ref[b] - m[b]);
            p.x[b] = x;
            if !(p.usable[b] && x.is_finite()) {
                continue;
            }
            // The previous DIT's stretch on this baseline is the open one.
            let continues =
                same_dit && (bits_changed >> b) & 1 == 0 && prev_stretch.is_some_and(|s| s[b] != 0);
            let open = &mut self.open[b];
            if continues {
                open.add(x);
            } else {
                if open.id != 0 {
                    self.stretches[b].push_back(*open);
                }
                *open = StretchMean::new(self.next_stretch, x);
                self.next_stretch += 1;
            }
            p.stretch[b] = open.id;
        }
        self.prev = Some(Tags {
            source,
            state: p.recorded_state,
            baseline_state: p.recorded_baseline_state,
            stretch: p.stretch,
        });
    }

    fn output_next(&mut self) -> SetPointOutput {
        let index = self.output;
        self.output += 1;
        let p = &self.ring[index & (RING - 1)];
        let u_mod = p
            .pattern
            .map_or(p.dit_rule_u_mod, |k| MODULATION_PATTERNS[k]);
        let key = p.pattern.map_or(p.dit_rule_frame, |k| k as u64);
        let mut new_frame = self
            .last_out
            .is_none_or(|(s, _, k)| s != p.source || k != key);
        if !new_frame && p.source == SetPointSource::Steps && self.frame_len >= 2 * self.frame_dits
        {
            new_frame = true;
            self.counts.long_frames_cut += 1;
        }
        if new_frame {
            let f = self.frame.map_or(0, |f| f + 1);
            self.frame = Some(f);
            self.frame_len = 0;
            self.counts.frames += 1;
            if p.source == SetPointSource::Steps {
                self.counts.frames_steps += 1;
            }
        }
        self.frame_len += 1;
        self.last_out = Some((p.source, index, key));
        let mut residual = [f64::NAN; N_BASE];
        for b in 0..N_BASE {
            let id = p.stretch[b];
            if id == 0 {
                continue;
            }
            let means = &mut self.stretches[b];
            while means.front().is_some_and(|s| s.id < id) {
                means.pop_front();
            }
            let open = &self.open[b];
            match means.front().or((open.id == id).then_some(open)) {
                // Too short a stretch says little of its offset: the mean of a few DITs is
                // the DITs themselves (one alone would have a residual of exactly 0).
                Some(s) if s.count as usize >= MIN_STRETCH_DITS => {
                    residual[b] = wrap(p.x[b] - s.mean());
                }
                _ => {}
            }
        }
        SetPointOutput {
            science_frame: self.frame.unwrap_or(0),
            u_mod,
            source: p.source,
            residual,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::recording::{decode_steps, encode_steps};
    use std::f64::consts::PI;

    fn input(steps: Option<[f64; N_TEL]>, phi: [f64; N_BASE]) -> SetPointInput {
        SetPointInput {
            steps,
            dit_rule_frame: 0,
            dit_rule_u_mod: [0.0; N_TEL],
            phi,
            ref_phi: [0.0; N_BASE],
            tracked: [true; N_BASE],
            measured: [true; N_BASE],
            recorded_state: Some(2),
            recorded_baseline_state: Some(0x3f0),
        }
    }

    fn run(tr: &mut SetPointTracker, inputs: &[SetPointInput]) -> Vec<SetPointOutput> {
        let mut out: Vec<_> = inputs.iter().filter_map(|x| tr.push(x)).collect();
        while let Some(o) = tr.flush() {
            out.push(o);
        }
        assert_eq!(out.len(), inputs.len());
        out
    }

    /// Recorded patterns that switch 3 DITs after the DIT rule would: the frames are the
    /// recorded runs, the residual removes the recorded modulation and the constant offset.
    #[test]
    fn frames_and_set_point_follow_steps() {
        let mut tr = SetPointTracker::new(0.011, 909.0); // 10 DITs per frame
        let offset = [0.3, -1.0, 2.0, 0.1, 0.0, -2.5];
        let mut inputs = vec![];
        let mut truth = vec![];
        for n in 0..1000usize {
            let k = ((n + 7) / 10) % 4;
            let pattern = MODULATION_PATTERNS[k];
            let m = pistons_to_opd(&pattern);
            let r = 0.05 * ((n as f64) * 0.37).sin();
            let phi = std::array::from_fn(|b| wrap(m[b] + offset[b] + r));
            let mut x = input(Some(decode_steps(encode_steps(&pattern))), phi);
            x.dit_rule_frame = (n / 10) as u64;
            x.dit_rule_u_mod = MODULATION_PATTERNS[(n / 10) % 4];
            inputs.push(x);
            truth.push(r);
        }
        let out = run(&mut tr, &inputs);
        let mean = truth.iter().sum::<f64>() / truth.len() as f64;
        for (n, o) in out.iter().enumerate() {
            assert_eq!(o.source, SetPointSource::Steps);
            assert_eq!(o.science_frame, ((n + 7) / 10) as u64, "DIT {n}");
            assert_eq!(o.u_mod, MODULATION_PATTERNS[((n + 7) / 10) % 4]);
            for b in 0..N_BASE {
                // The circular mean of the stretch is the offset plus the mean of r (to second
                // order in r).
                assert!((o.residual[b] - (truth[n] - mean)).abs() < 2e-3, "DIT {n}");
            }
        }
        let c = tr.counts();
        assert_eq!((c.dits_steps, c.dits_dit_rule, c.frames), (1000, 0, 101));
    }

    /// A word that is no pattern alone between two DITs of one pattern keeps it; two missing
    /// rows and a one-DIT pattern fall back to the DIT rule for those DITs, counted; a non-zero
    /// pattern held for long is cut every two science DITs; pattern 0 held for long is no
    /// modulation: the DIT rule after two science DITs.
    #[test]
    fn bad_steps_fall_back_to_the_dit_rule() {
        let mut tr = SetPointTracker::new(0.011, 909.0);
        let p = |k: usize| Some(decode_steps(encode_steps(&MODULATION_PATTERNS[k])));
        let mut inputs: Vec<SetPointInput> = (0..140).map(|_| input(p(1), [0.0; N_BASE])).collect();
        inputs[15].steps = Some([0.1, 0.0, 0.0, 0.0]);
        inputs[30].steps = None;
        inputs[31].steps = None;
        inputs[40].steps = p(2);
        for (n, x) in inputs.iter_mut().enumerate() {
            if (60..100).contains(&n) {
                x.steps = p(3);
            } else if n >= 100 {
                x.steps = p(0);
            }
            x.dit_rule_frame = n as u64 / 10;
        }
        let out = run(&mut tr, &inputs);
        assert_eq!(out[15].source, SetPointSource::Steps);
        assert_eq!(out[15].u_mod, MODULATION_PATTERNS[1]);
        assert_eq!(out[15].science_frame, out[14].science_frame);
        assert_eq!(out[16].science_frame, out[14].science_frame);
        for n in [30, 31, 40] {
            assert_eq!(out[n].source, SetPointSource::DitRule, "DIT {n}");
        }
        assert_ne!(out[30].science_frame, out[29].science_frame);
        assert_ne!(out[40].science_frame, out[39].science_frame);
        assert_eq!(out[30].science_frame, out[31].science_frame);
        assert_ne!(out[41].science_frame, out[40].science_frame);
        let c = tr.counts();
        assert_eq!(
            (
                c.steps_inherited,
                c.steps_missing,
                c.steps_flicker,
                c.steps_invalid
            ),
            (1, 2, 1, 0)
        );
        // The first 30 DITs of pattern 1 (DIT 15 kept it) and 40 DITs of pattern 3: frames of
        // 20 DITs.
        assert_eq!(c.long_frames_cut, 2);
        assert_eq!(out[19].science_frame + 1, out[20].science_frame);
        assert_eq!(out[79].science_frame + 1, out[80].science_frame);
        // 40 DITs of pattern 0: 20 recorded, then the DIT rule (its frames, every 10 DITs).
        assert_eq!(c.steps_unmodulated, 20);
        assert!(out[100..120]
            .iter()
            .all(|o| o.source == SetPointSource::Steps));
        assert!(out[120..]
            .iter()
            .all(|o| o.source == SetPointSource::DitRule));
        assert_eq!(out[129].science_frame + 1, out[130].science_frame);
        assert_eq!(c.dits_dit_rule, 23);
        // A pattern changing every DIT: all but the first and last on the DIT rule.
        let mut tr = SetPointTracker::new(0.011, 909.0);
        let alt: Vec<_> = (0..50).map(|n| input(p(n % 4), [0.0; N_BASE])).collect();
        run(&mut tr, &alt);
        assert_eq!(tr.counts().steps_flicker, 48);
    }

    /// A tracking stretch of fewer than [`MIN_STRETCH_DITS`] DITs has no residual (its own
    /// mean would make it 0).
    #[test]
    fn short_stretches_have_no_residual() {
        let mut tr = SetPointTracker::new(0.5, 909.0);
        let steps = Some(decode_steps(encode_steps(&MODULATION_PATTERNS[1])));
        let inputs: Vec<SetPointInput> = (0..600)
            .map(|n| {
                let mut x = input(steps, [0.4; N_BASE]);
                // Baseline 12 tracked for 5 DITs only, then for 300.
                x.tracked[0] = (100..105).contains(&n) || (200..500).contains(&n);
                x
            })
            .collect();
        let out = run(&mut tr, &inputs);
        assert!(out[100..105].iter().all(|o| o.residual[0].is_nan()));
        assert!(out[200..500].iter().all(|o| o.residual[0].abs() < 1e-12));
    }

    /// The stretch mean against the circular mean: for a scatter of 0.3 rad about 3.0 rad
    /// (the values wrap across ±π) the two agree to 1e-3 rad; it does not depend on where the
    /// first value fell.
    #[test]
    fn stretch_mean_is_the_circular_mean_for_a_small_scatter() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let xs: Vec<f64> = (0..1000)
            .map(|_| wrap(3.0 + 0.3 * rng.sample::<f64, _>(rand_distr::StandardNormal)))
            .collect();
        let mut m = StretchMean::new(1, xs[0]);
        for &x in &xs[1..] {
            m.add(x);
        }
        let (s, c) = xs
            .iter()
            .fold((0.0, 0.0), |(s, c), x| (s + x.sin(), c + x.cos()));
        let circular = s.atan2(c);
        assert!(
            wrap(m.mean() - circular).abs() < 1e-3,
            "{} vs {circular}",
            m.mean()
        );
    }

    /// A pattern is recognised by its baseline phases: a piston common to the beams is none.
    #[test]
    fn patterns_up_to_a_common_piston() {
        assert_eq!(pattern_of(&[PI, PI, 0.0, 0.0]), Some(1));
        assert_eq!(
            pattern_of(&[3.0 * PI / 2.0, 3.0 * PI / 2.0, PI / 2.0, PI / 2.0]),
            Some(1)
        );
        assert_eq!(pattern_of(&[0.3; N_TEL]), Some(0));
        assert_eq!(pattern_of(&[PI / 8.0, 0.0, 0.0, 0.0]), None);
        for (k, p) in MODULATION_PATTERNS.iter().enumerate() {
            assert_eq!(pattern_of(&decode_steps(encode_steps(p))), Some(k));
        }
    }

    /// The offset is estimated per tracking stretch: a baseline that stops being tracked and
    /// comes back with another offset has the new one removed; untracked DITs have no residual.
    #[test]
    fn offsets_per_tracking_stretch() {
        let mut tr = SetPointTracker::new(0.5, 909.0);
        let inputs: Vec<SetPointInput> = (0..2000)
            .map(|n| {
                let off = if n < 1000 { 1.0 } else { -2.0 };
                // A pattern held all along (not 0, which would be no modulation): the set
                // point stays the recorded one.
                let steps = decode_steps(encode_steps(&MODULATION_PATTERNS[1]));
                let mut x = input(Some(steps), [wrap(off + 0.01 * PI); N_BASE]);
                x.tracked[2] = !(995..1005).contains(&n);
                x
            })
            .collect();
        let out = run(&mut tr, &inputs);
        for (n, o) in out.iter().enumerate() {
            if (995..1005).contains(&n) {
                assert!(o.residual[2].is_nan());
                continue;
            }
            assert!(o.residual[2].abs() < 1e-12, "DIT {n}: {}", o.residual[2]);
            // Baseline 1 never stopped tracking: one stretch, two offsets, a mean between.
            if n >= 1000 {
                assert!(o.residual[1].abs() > 1.0, "DIT {n}");
            }
        }
    }
}
