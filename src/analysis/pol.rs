//! Pseudo-open-loop phase (Eq. "eq:atm", DESIGN.md §5 "POL") and the residual phase.
//!
//! The disturbance a baseline saw is what the detector measured minus what the actuators did:
//!
//! `Φ_ATM = unwrap(wrap(Φ − M·[FIR_piezo(u_piezo) + FIR_DL(DL)] − Ref_Φ))`
//!
//! with `FIR_piezo(u)_t = Σ_{k=1..5} a_{t,k} u_{t,n−k}` (taps in rad/V of Table "tb:gain", the
//! commands in volts from `PIEZO_DL_OFFSET`) and `FIR_DL(DL)_t = (2π/λ0)·DL_{t,n−d}` (metres
//! from `VLTI_DL_OFFSET`, a pure delay of `d` DIT, DESIGN.md §10). The actuators are removed
//! *before* unwrapping: a 2π group-delay jump seen through the piezo taps makes single-DIT phase
//! steps of 2.5–4 rad that no unwrapping of Φ alone can follow.
//!
//! **Continuity.** Unwrapping follows a *stretch* of DITs. A stretch starts at a DIT at or above
//! the S/N threshold (`snr_gd`, a *good* DIT); a constant-velocity Kalman filter of the
//! continuous phase (`PhaseTracker`: measurements weighted by the core's Var Φ of Eq.
//! "eq:varPhi", white acceleration noise adapted to the normalised innovations) predicts where
//! each next DIT's phase lies, and the DIT takes the side of π nearest that prediction — drift
//! included, which the previous DIT alone does not give at S/N ≈ 2. A DIT is *in reach* when
//! `3·√(P_pred + VarΦ) ≤ π`; below the threshold it is then *bridged* (it has a POL and updates
//! the filter with its large variance), else it has none and the stretch waits for the next DIT
//! in reach, for at most [`MAX_BRIDGE_DITS`]. A good DIT out of reach starts a new stretch. A
//! gap in TIME, a missing or non-finite command row (the piezo history then refills for five
//! DITs) and a non-finite phase end the stretch; a beam whose flux falls below
//! [`FLUX_DROP_FRACTION`] of its recent mean (the S/N, a 5-DIT average, sees a sudden drop-out
//! only DITs later) gives its baselines no POL for that DIT, as a DIT out of reach.
//!
//! **Fringe order, estimated at every DIT, checked every few.** `R·Ψ` is the total phase of the baseline without 2π
//! ambiguity (within the coherence length), averaged over the last `gd_window` DITs, so each DIT
//! whose window lies in the stretch (at most half of its DITs without a phase) gives an estimate
//! of the order in fringes, `a_n = (R·Ψ_n − ⟨u + M·act + Ref_Φ⟩_window) / 2π` (comparing with
//! the instantaneous phase instead is a fringe off after every modulation step: Ψ lags it by
//! half its window). One window's `a_n` is too noisy to decide a fringe at low S/N (1.8 rad of
//! `R·Ψ` noise at S/N ≈ 3), so the POL is an offline product: the output of DIT `m` comes
//! [`POL_LOOKAHEAD`] DITs after its input, and in between the orders decided on later DITs
//! apply to it:
//! - a stretch is anchored, from its first DIT, as soon as the mean of its estimates is within
//!   `0.5 − 3·SE` of a whole number ([`ANCHOR_SIGMAS`]; SE from the estimates' own scatter,
//!   measured on pairs a window apart); DITs output before that have no POL;
//! - then every [`CHECK_STRIDE`] DITs (an estimate comes with every DIT) the mean of the trailing
//!   [`CHECK_DITS`] estimates is compared with the order in force; further than the larger of
//!   half a fringe plus [`ORDER_HYSTERESIS`] and 4 SE ([`CHECK_SIGMAS`]) the continuity has
//!   slipped: the order is corrected from the DIT not yet output whose step went furthest
//!   (beyond π/2) in the slip's direction, else from the first DIT not yet output, and the
//!   correction counted ([`PolReconstructor::order_changes`]). A slip found within the
//!   lookahead leaves no DIT a fringe off; one found later is corrected from the first DIT not
//!   yet output. A stretch none of whose DITs is out yet is re-anchored instead (not counted).
//!
//! Memory: rings of [`ORDER_RING`] DITs of the six baselines (more for a group-delay window beyond 126
//! DITs), nothing that grows with the exposure.
//!
//! **Layout.** The input side's work of every DIT (the continuity, the group-delay window, the
//! order estimate and its noise) is the same straight-line arithmetic on every baseline, so it
//! runs on the six at once, two to a vector (`step_lanes`, `wide::f64x2`): per-baseline state
//! in lanes (`Lanes`), the order ring and the window as rows of six. Only IEEE operations
//! and selects, so the results are those of the scalar code bit for bit, in every build. The
//! decisions (anchoring, corrections, the stretches' bookkeeping) stay baseline by baseline.
//!
//! The residual of a DIT against the recorded loop's set point is
//! [`crate::analysis::set_point`]'s.

use crate::config::PIEZO_TAPS;
use crate::geometry::{pistons_to_opd, N_BASE, N_TEL};
use crate::lanes::{add_where, clamp_x2, count_where, finite, load, mask, min_x2, store};
use std::collections::VecDeque;
use std::f64::consts::{PI, TAU};
use wide::f64x2;

/// DITs between a DIT's input and its POL ([`PolReconstructor::push`] returns the POL of the
/// DIT pushed this many DITs earlier): the lookahead of the order decision.
pub const POL_LOOKAHEAD: usize = 256;
/// A stretch's order is anchored when the mean of its estimates is this many standard errors
/// inside half a fringe of a whole number.
pub const ANCHOR_SIGMAS: f64 = 3.0;
/// A correction needs the trailing mean this many standard errors from the order in force (and
/// half a fringe plus [`ORDER_HYSTERESIS`] at least).
pub const CHECK_SIGMAS: f64 = 4.0;
/// One order estimate's standard deviation at S/N 1 (fringes): the 1.8 rad of `R·Ψ` at
/// S/N ≈ 3 scaled as 1/S/N, the variance assumed before the scatter is measured.
const ESTIMATE_SIGMA_AT_SNR_1: f64 = 0.86;
/// Bounds of that assumed variance (fringes²), and the weight of each pair of estimates in
/// the measured one (≈ 200-estimate memory).
const ESTIMATE_VAR_MIN: f64 = 1e-4;
const ESTIMATE_VAR_MAX: f64 = 1.0;
const ESTIMATE_VAR_WEIGHT: f64 = 0.005;
/// The trailing window (DITs) of order estimates compared with the order in use.
pub const CHECK_DITS: usize = 128;
/// The order is checked every this many DITs (the estimates' noise is followed at every one).
pub const CHECK_STRIDE: usize = 8;
/// Margin beyond half a fringe (in fringes) before the order in use is corrected: the mean of
/// the estimates hovers near 0.5 for a few DITs after a slip, and one correction is made, not a
/// flicker of them.
pub const ORDER_HYSTERESIS: f64 = 0.1;
/// Entries of the order ring at least: a DIT's entry must stay until its output, the
/// search for a slip looks `POL_LOOKAHEAD` back and the estimates' noise a window back (a
/// group-delay window longer than `ORDER_RING − POL_LOOKAHEAD − CHECK_DITS − 2`, 126 DITs, makes
/// the rings longer).
pub const ORDER_RING: usize = 512;
/// A bridged DIT's distance from the last good DIT may have at most this standard deviation:
/// `π / 3` (3σ = π).
const BRIDGE_SIGMAS: f64 = 3.0;
/// The longest run of DITs below the threshold a stretch survives.
pub const MAX_BRIDGE_DITS: usize = 128;
/// The tracker's acceleration noise: start (rad²/DIT³), bounds, and the rate at which the
/// normalised innovation adapts it (a factor `exp(rate·(ν²/S − 1))` per good DIT, to second
/// order, ν²/S at most 9).
const ACCEL_VAR_START: f64 = 1e-3;
const ACCEL_VAR_MIN: f64 = 1e-8;
const ACCEL_VAR_MAX: f64 = 10.0;
const ACCEL_ADAPT: f64 = 0.02;
/// The velocity variance a new stretch's tracker starts with ((rad/DIT)²).
const VELOCITY_VAR_START: f64 = 0.01;

/// A constant-velocity Kalman filter of a stretch's continuous phase `u` (rad, rad/DIT): it
/// predicts where the next DIT's phase lies, drift included, so that the side of π is chosen
/// against the prediction and a DIT is in reach when prediction and measurement are good to π/3
/// together. Measurements are weighted by their Var Φ; white acceleration noise. Two
/// baselines' filters side by side (the lanes of [`Lanes`]); the DIT of the last update, `n`,
/// is a float (exact below 2⁵³), `−∞` where a baseline has no filter.
#[derive(Debug, Clone, Copy)]
struct PhaseTracker {
    p: f64x2,
    v: f64x2,
    p00: f64x2,
    p01: f64x2,
    p11: f64x2,
    n: f64x2,
}

impl PhaseTracker {
    /// The state propagated to DIT `m` (≥ the last update), with acceleration noise `qa`.
    #[inline(always)]
    fn predict(&self, m: f64x2, qa: f64x2) -> PhaseTracker {
        let k = m - self.n;
        let qk = qa * k;
        let (two, half, third) = (
            f64x2::splat(2.0),
            f64x2::splat(0.5),
            f64x2::splat(1.0 / 3.0),
        );
        PhaseTracker {
            p: self.p + k * self.v,
            v: self.v,
            p00: self.p00 + k * (two * self.p01 + k * (self.p11 + qk * third)),
            p01: self.p01 + k * (self.p11 + half * qk),
            p11: self.p11 + qk,
            n: m,
        }
    }

    /// The prediction `self` updated with a measurement `u`; `inv_s` is the inverse of the
    /// innovation's variance (the prediction's plus the measurement's).
    #[inline(always)]
    fn update(self, u: f64x2, inv_s: f64x2) -> PhaseTracker {
        let t = self;
        let one = f64x2::ONE;
        let (kp, kv) = (t.p00 * inv_s, t.p01 * inv_s);
        let e = u - t.p;
        PhaseTracker {
            p: t.p + kp * e,
            v: t.v + kv * e,
            p00: (one - kp) * t.p00,
            p01: (one - kp) * t.p01,
            p11: t.p11 - kv * t.p01,
            n: t.n,
        }
    }

    /// `a` where `mask` is set, else `b`, lane by lane.
    #[inline(always)]
    fn select(mask: f64x2, a: PhaseTracker, b: PhaseTracker) -> PhaseTracker {
        PhaseTracker {
            p: mask.select(a.p, b.p),
            v: mask.select(a.v, b.v),
            p00: mask.select(a.p00, b.p00),
            p01: mask.select(a.p01, b.p01),
            p11: mask.select(a.p11, b.p11),
            n: mask.select(a.n, b.n),
        }
    }
}

/// [`crate::geometry::wrap`] on two lanes, bit for bit (an angle already in `[−π, π)` is
/// returned as it is).
#[inline(always)]
fn wrap_x2(x: f64x2) -> f64x2 {
    let (pi, tau) = (f64x2::splat(PI), f64x2::splat(2.0 * PI));
    let y = x - tau * ((x + pi) / tau).floor();
    // Rounding can land exactly on π (or just below −π) for inputs near an odd multiple of π.
    let y = y
        .simd_ge(pi)
        .select(y - tau, y.simd_lt(-pi).select(y + tau, y));
    (x.simd_ge(-pi) & x.simd_lt(pi)).select(x, y)
}

/// The actuator models POL needs.
#[derive(Debug, Clone, PartialEq)]
pub struct ActuatorPhaseModel {
    /// Piezo taps a_1..a_5 per beam (rad/V).
    pub piezo_taps: [[f64; PIEZO_TAPS]; N_TEL],
    /// Pure delay of the delay lines (DIT).
    pub dl_delay: usize,
    /// λ0 (µm).
    pub lambda0_um: f64,
}

/// One DIT of input to the POL reconstruction.
#[derive(Debug, Clone, Copy)]
pub struct PolInput {
    /// Measured phase delay Φ (rad, wrapped).
    pub phi: [f64; N_BASE],
    /// Phase variance Var Φ of this DIT (rad², Eq. "eq:varPhi"; +∞ while invalid).
    pub var_phi: [f64; N_BASE],
    /// Reference vector Ref_Φ (rad).
    pub ref_phi: [f64; N_BASE],
    /// Group delay Ψ (rad of Ψ) and whether it is valid.
    pub psi: [f64; N_BASE],
    /// Ψ valid this DIT.
    pub psi_valid: bool,
    /// S/N per baseline.
    pub snr: [f64; N_BASE],
    /// Recorded piezo command of this DIT (V), `PIEZO_DL_OFFSET`; `None` when the row is
    /// missing.
    pub piezo_volts: Option<[f64; N_TEL]>,
    /// Recorded delay-line offsets of this DIT (m), `VLTI_DL_OFFSET` (0 when absent).
    pub dl_m: [f64; N_TEL],
    /// A gap in TIME precedes this DIT.
    pub after_gap: bool,
    /// Flux per beam this DIT (any unit).
    pub flux: [f64; N_TEL],
}

/// A beam whose flux falls below this fraction of its recent mean has no fringes this DIT: the
/// S/N estimate (a 5-DIT average) sees a sudden drop-out only some DITs later.
pub const FLUX_DROP_FRACTION: f64 = 0.25;
/// Weight of a DIT in the recent mean flux (≈ 100-DIT memory).
const FLUX_EMA_WEIGHT: f64 = 0.01;

/// DITs without a POL on one baseline, by cause (`unusable` and `out_of_reach` are counted as
/// the DITs come in, `unanchored` as they go out: the totals are whole after the last output).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PolMissing {
    /// No usable input: a gap in TIME, a missing or non-finite command row (and the five DITs
    /// that refill the piezo history), a flux drop-out of one of its beams, a non-finite phase.
    pub unusable: u64,
    /// Below the S/N threshold and out of reach of the last good DIT, or before any good DIT.
    pub out_of_reach: u64,
    /// In a stretch whose order could not be anchored (fewer than a window's worth of
    /// estimates: too short, or Ψ invalid).
    pub unanchored: u64,
}

/// The input side's state that every DIT touches, one lane per baseline (the order of
/// [`crate::geometry::BASELINES`]), so that the six baselines' arithmetic runs in the vector
/// lanes of [`step_lanes`]. The integers in it (DIT indices, counts, stretch numbers) are
/// floats, exact below 2⁵³.
#[derive(Debug, Clone)]
struct Lanes {
    /// The open stretch's phase tracker ([`PhaseTracker`]'s fields); `t_n = −∞`: none.
    t_p: [f64; N_BASE],
    t_v: [f64; N_BASE],
    t_p00: [f64; N_BASE],
    t_p01: [f64; N_BASE],
    t_p11: [f64; N_BASE],
    t_n: [f64; N_BASE],
    /// The tracker's acceleration noise (rad² per DIT³), adapted to the innovations.
    accel_var: [f64; N_BASE],
    /// Variance of one order estimate about the order (fringes²), from their scatter; before
    /// any is measured, from the S/N of the first estimate's DIT; NaN before the first estimate.
    estimate_var: [f64; N_BASE],
    /// The open stretch's running order sums.
    cum_a: [f64; N_BASE],
    cum_n: [f64; N_BASE],
    /// Sum and count of the finite total phases `u + M·act + Ref_Φ` in the group-delay window
    /// ([`PolReconstructor`]'s `window`); it spans the DITs since the open stretch's start, up to
    /// `gd_window` (before the first stretch, since DIT 0).
    window_sum: [f64; N_BASE],
    window_count: [f64; N_BASE],
    /// The most recent stretch: its number (0: none yet; a baseline's stretches are numbered
    /// 1, 2, …), its first DIT and its last DIT with a `u` (the [`Stretch`] in `stretches` has
    /// the last one only once it is closed).
    open_id: [f64; N_BASE],
    open_start: [f64; N_BASE],
    open_last: [f64; N_BASE],
    /// [`PolMissing`]'s `unusable` and `out_of_reach`.
    unusable: [f64; N_BASE],
    out_of_reach: [f64; N_BASE],
}

impl Lanes {
    fn new() -> Self {
        Lanes {
            t_p: [0.0; N_BASE],
            t_v: [0.0; N_BASE],
            t_p00: [0.0; N_BASE],
            t_p01: [0.0; N_BASE],
            t_p11: [0.0; N_BASE],
            t_n: [f64::NEG_INFINITY; N_BASE],
            accel_var: [ACCEL_VAR_START; N_BASE],
            estimate_var: [f64::NAN; N_BASE],
            cum_a: [0.0; N_BASE],
            cum_n: [0.0; N_BASE],
            window_sum: [0.0; N_BASE],
            window_count: [0.0; N_BASE],
            open_id: [0.0; N_BASE],
            open_start: [0.0; N_BASE],
            open_last: [0.0; N_BASE],
            unusable: [0.0; N_BASE],
            out_of_reach: [0.0; N_BASE],
        }
    }
}

/// One DIT of the six baselines in the order ring.
#[derive(Debug, Clone, Copy)]
struct Entries {
    /// Continuous value `u` in its stretch (rad, arbitrary multiple of 2π); NaN outside one.
    u: [f64; N_BASE],
    /// The stretch's number (0: none).
    stretch: [f64; N_BASE],
    /// Sum and count of the order estimates `a` of the stretch up to this DIT.
    cum_a: [f64; N_BASE],
    cum_n: [f64; N_BASE],
    /// This DIT's order estimate (NaN: none).
    a: [f64; N_BASE],
}

impl Entries {
    const NONE: Entries = Entries {
        u: [f64::NAN; N_BASE],
        stretch: [0.0; N_BASE],
        cum_a: [0.0; N_BASE],
        cum_n: [0.0; N_BASE],
        a: [f64::NAN; N_BASE],
    };
}

/// What is fixed for one DIT of [`step_lanes`].
#[derive(Debug, Clone, Copy)]
struct LaneDit {
    /// The DIT.
    n: f64,
    /// No gap before it and a full piezo history.
    inputs_ok: bool,
    snr_threshold: f64,
    r_factor: f64,
    gd_window: f64,
}

/// What DIT `n` did on each baseline, for the decisions taken baseline by baseline.
#[derive(Debug, Clone, Copy)]
struct LaneStep {
    /// It has a `u`.
    has_u: [bool; N_BASE],
    /// It opened a stretch; `prev_last`: the last DIT with a `u` of the stretch before.
    new_stretch: [bool; N_BASE],
    prev_last: [f64; N_BASE],
}

/// DIT `n` of the six baselines, the continuity and the order estimate (module documentation),
/// as the same straight-line arithmetic in every lane, two baselines to a vector: `window` is
/// the group-delay window's slot this DIT takes, `entry` its slot of the order ring,
/// `a_window_ago` the order estimates `gd_window` DITs before.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn step_lanes(
    l: &mut Lanes,
    window: &mut [f64; N_BASE],
    entry: &mut Entries,
    a_window_ago: &[f64; N_BASE],
    x: &PolInput,
    actuator_phase: &[f64; N_BASE],
    dropped: &[bool; N_BASE],
    dit: LaneDit,
) -> LaneStep {
    let splat = f64x2::splat;
    let (zero, one, nan) = (f64x2::ZERO, f64x2::ONE, splat(f64::NAN));
    let n = splat(dit.n);
    let inputs_ok = mask(dit.inputs_ok, dit.inputs_ok);
    let psi_valid = mask(x.psi_valid, x.psi_valid);
    let gd_window = splat(dit.gd_window);
    let bridge = splat(MAX_BRIDGE_DITS as f64);
    let mut step = LaneStep {
        has_u: [false; N_BASE],
        new_stretch: [false; N_BASE],
        prev_last: l.open_last,
    };
    for c in 0..N_BASE / 2 {
        let w = wrap_x2(load(&x.phi, c) - load(actuator_phase, c) - load(&x.ref_phi, c));
        // A NaN delay-line position in the history makes `w` NaN: the stretch ends, and the NaN
        // stays out of the continuity. A flux drop-out measures no fringes: no `u`, but the
        // stretch goes on when the next good DIT is within reach (a short dip of a faint
        // beam); a longer one ends it there, as a DIT out of reach does.
        let usable = inputs_ok & finite(w);
        let valid = usable & !mask(dropped[2 * c], dropped[2 * c + 1]);
        let snr = load(&x.snr, c);
        let good = snr.simd_ge(splat(dit.snr_threshold));
        let var = load(&x.var_phi, c);
        let tracker = PhaseTracker {
            p: load(&l.t_p, c),
            v: load(&l.t_v, c),
            p00: load(&l.t_p00, c),
            p01: load(&l.t_p01, c),
            p11: load(&l.t_p11, c),
            n: load(&l.t_n, c),
        };
        // Where the stretch's tracker expects the phase, and whether DIT n is within reach of
        // that: 3σ of the prediction and the measurement within π (squared).
        let since = n - tracker.n;
        let in_time = since.simd_le(bridge);
        let accel_var = load(&l.accel_var, c);
        let pred = tracker.predict(n, accel_var);
        let s2 = in_time.select(pred.p00 + var, splat(f64::INFINITY));
        let inv_s2 = one / s2;
        // The normalised innovation adapts the tracker's acceleration noise (on the wrapped
        // innovation, in reach or not, so that an estimate too high once cannot keep every
        // later DIT out of reach); exp(x) to second order (|x| ≤ 0.16: within 7e-4).
        let e = wrap_x2(w - pred.p);
        let nis = min_x2(e * e * inv_s2, 9.0);
        let xa = splat(ACCEL_ADAPT) * (nis - one);
        let adapted = clamp_x2(
            accel_var * (one + xa * (one + splat(0.5) * xa)),
            ACCEL_VAR_MIN,
            ACCEL_VAR_MAX,
        );
        let adapt = valid & good & in_time & finite(nis);
        store(&mut l.accel_var, c, adapt.select(adapted, accel_var));
        let reach = in_time
            & finite(s2)
            & (splat(BRIDGE_SIGMAS * BRIDGE_SIGMAS) * s2).simd_le(splat(PI * PI));
        // In reach, the side of π nearest the prediction (ties to even: one instruction with
        // SSE4.1, and a tie is measure zero); out of reach, a good DIT opens a new stretch and
        // one below the threshold has no `u`.
        let u_reach = w + splat(TAU) * ((pred.p - w) * splat(1.0 / TAU)).round_ties_even();
        let has_u = valid & (reach | good);
        let new = valid & !reach & good;
        let u = reach.select(u_reach, w);
        // With a `u`: the updated prediction in reach, at a new stretch a new tracker (at the
        // measurement with its variance, no velocity, the starting velocity variance); without
        // one the tracker is kept, or ends.
        let updated = pred.update(u_reach, inv_s2);
        let next = PhaseTracker {
            p: reach.select(updated.p, w),
            v: updated.v & reach,
            p00: reach.select(updated.p00, var),
            p01: updated.p01 & reach,
            p11: reach.select(updated.p11, splat(VELOCITY_VAR_START)),
            n,
        };
        let ends = !usable | (!has_u & since.simd_gt(bridge));
        let kept = PhaseTracker {
            n: ends.select(splat(f64::NEG_INFINITY), tracker.n),
            ..tracker
        };
        let tracker = PhaseTracker::select(has_u, next, kept);
        store(&mut l.t_p, c, tracker.p);
        store(&mut l.t_v, c, tracker.v);
        store(&mut l.t_p00, c, tracker.p00);
        store(&mut l.t_p01, c, tracker.p01);
        store(&mut l.t_p11, c, tracker.p11);
        store(&mut l.t_n, c, tracker.n);
        // A new stretch: its sums start empty.
        let mut cum_a = load(&l.cum_a, c) & !new;
        let mut cum_n = load(&l.cum_n, c) & !new;
        let mut sum = load(&l.window_sum, c) & !new;
        let mut count = load(&l.window_count, c) & !new;
        let id = count_where(new, load(&l.open_id, c));
        store(&mut l.open_id, c, id);
        let start = new.select(n, load(&l.open_start, c));
        store(&mut l.open_start, c, start);
        // (No NaN here: `fast_min` is `min`.)
        let span = (n - start).fast_min(gd_window);
        let open_last = load(&l.open_last, c);
        store(&mut l.open_last, c, has_u.select(n, open_last));
        // The group-delay window: DIT n's total phase (NaN without `u`) in, the oldest out
        // once the window spans the stretch that far.
        let total = has_u.select(u + load(actuator_phase, c) + load(&x.ref_phi, c), nan);
        let old = load(window, c);
        let drop_old = span.simd_eq(gd_window) & finite(old);
        sum -= drop_old & old;
        count -= drop_old & one;
        store(window, c, total);
        let add = finite(total);
        sum = add_where(add, sum, total);
        count = count_where(add, count);
        let span = (n - start + one).fast_min(gd_window);
        // Ψ averages the last `gd_window` DITs: compared with the mean total phase of the same
        // DITs (a modulation step inside the window moves both alike; the window's DITs
        // without `u`, at most half of them, are left out of the mean).
        let psi = load(&x.psi, c);
        let estimated = has_u
            & span.simd_eq(gd_window)
            & (splat(2.0) * count).simd_ge(gd_window)
            & psi_valid
            & finite(psi);
        let mean = sum / count;
        let a = (splat(dit.r_factor) * psi - mean) / splat(2.0 * PI);
        cum_a = add_where(estimated, cum_a, a);
        cum_n = count_where(estimated, cum_n);
        // The estimates' noise: assumed from the S/N of the first one (an invalid S/N, 0 or
        // NaN, assumes the largest), then measured on pairs a window apart (independent
        // windows, Var = 2σ²), so that a slip, which moves the estimates by a whole fringe for
        // a window only, hardly raises it (the difference is clipped to a fringe).
        let sigma = splat(ESTIMATE_SIGMA_AT_SNR_1) / snr;
        let first = finite(sigma).select(sigma * sigma, splat(ESTIMATE_VAR_MAX));
        let estimate_var = load(&l.estimate_var, c);
        let estimate_var = (estimated & estimate_var.is_nan()).select(
            clamp_x2(first, ESTIMATE_VAR_MIN, ESTIMATE_VAR_MAX),
            estimate_var,
        );
        let d = clamp_x2(a - load(a_window_ago, c), -1.0, 1.0);
        let measured = estimated & n.simd_ge(start + gd_window) & finite(d);
        let measured_var =
            estimate_var + splat(ESTIMATE_VAR_WEIGHT) * (splat(0.5) * d * d - estimate_var);
        store(
            &mut l.estimate_var,
            c,
            measured.select(measured_var, estimate_var),
        );
        store(&mut l.cum_a, c, cum_a);
        store(&mut l.cum_n, c, cum_n);
        store(&mut l.window_sum, c, sum);
        store(&mut l.window_count, c, count);
        store(&mut entry.u, c, has_u.select(u, nan));
        store(&mut entry.stretch, c, has_u.select(id, zero));
        store(&mut entry.cum_a, c, cum_a);
        store(&mut entry.cum_n, c, cum_n);
        store(&mut entry.a, c, estimated.select(a, nan));
        let unusable = load(&l.unusable, c);
        store(&mut l.unusable, c, count_where(!valid, unusable));
        let out_of_reach = load(&l.out_of_reach, c);
        store(
            &mut l.out_of_reach,
            c,
            count_where(valid & !has_u, out_of_reach),
        );
        let (has_u, new) = (has_u.to_bitmask(), new.to_bitmask());
        for k in 0..2 {
            step.has_u[2 * c + k] = has_u & (1 << k) != 0;
            step.new_stretch[2 * c + k] = new & (1 << k) != 0;
        }
    }
    step
}

/// A stretch whose DITs are still in the ring (its number a float, as in [`Lanes`]).
#[derive(Debug, Clone, Copy)]
struct Stretch {
    id: f64,
    start: usize,
    last: usize,
}

/// From DIT `from` on, the DITs of stretch `stretch` have the fringe order `order`.
#[derive(Debug, Clone, Copy)]
struct OrderFrom {
    stretch: f64,
    from: usize,
    order: f64,
}

/// One baseline's order estimates: its lane of the order ring and their noise.
#[derive(Debug, Clone, Copy)]
struct Estimates<'a> {
    ring: &'a [Entries],
    b: usize,
    /// Variance of one estimate (fringes², NaN: none yet).
    var: f64,
    gd_window: usize,
}

impl<'a> Estimates<'a> {
    /// Baseline `b`'s estimates in `ring`, their noise from `lanes`.
    fn of(ring: &'a [Entries], lanes: &Lanes, b: usize, gd_window: usize) -> Self {
        Estimates {
            ring,
            b,
            var: lanes.estimate_var[b],
            gd_window,
        }
    }

    /// DIT `n`'s entry of the ring (its length is a power of two).
    fn at(&self, n: usize) -> &Entries {
        &self.ring[n & (self.ring.len() - 1)]
    }

    /// Sum and count of the order estimates of `stretch` over DITs `lo ..= hi` (in it).
    fn sum(&self, stretch: Stretch, lo: usize, hi: usize) -> (f64, u32) {
        let (b, end) = (self.b, self.at(hi));
        // The counts are whole numbers held as floats.
        if lo > stretch.start {
            let before = self.at(lo - 1);
            (
                end.cum_a[b] - before.cum_a[b],
                (end.cum_n[b] - before.cum_n[b]) as u32,
            )
        } else {
            (end.cum_a[b], end.cum_n[b] as u32)
        }
    }

    /// The standard error (fringes) of the mean of `count` consecutive order estimates: they
    /// are averages over `gd_window` DITs, so `count` of them hold about `count / gd_window`
    /// independent ones (one, when fewer than a window).
    fn standard_error(&self, count: u32) -> f64 {
        let var = if self.var.is_nan() {
            ESTIMATE_VAR_MAX
        } else {
            self.var
        };
        let gd_window = self.gd_window as f64;
        (var * gd_window / f64::from(count).max(gd_window)).sqrt()
    }

    /// The mean of `count` estimates summing to `sum`, when it says which order it is with
    /// confidence: within `0.5 − ANCHOR_SIGMAS·SE` of a whole number.
    fn confident_order(&self, sum: f64, count: u32) -> Option<f64> {
        if count == 0 {
            return None;
        }
        let mean = sum / f64::from(count);
        let se = self.standard_error(count);
        ((mean - mean.round()).abs() + ANCHOR_SIGMAS * se <= 0.5).then(|| mean.round())
    }
}

/// Per-baseline state of the reconstruction that is not in [`Lanes`]: the stretches and the
/// orders decided for them, and the output side.
#[derive(Debug, Clone)]
struct BaselineOrder {
    /// The first DIT at which the order may be checked again.
    next_check: usize,
    stretches: VecDeque<Stretch>,
    /// The orders decided on the input side, in DIT order; the output side takes the one in
    /// force at its DIT (so a correction reaches back to the slip for the DITs not yet out).
    orders: VecDeque<OrderFrom>,
    /// The output side: the stretch of the last output DIT and the order in use there (fringes).
    out_stretch: f64,
    out_order: Option<f64>,
    anchored_once: bool,
    reanchors: u32,
    order_changes: u32,
    /// [`PolMissing`]'s `unanchored`.
    unanchored: u64,
}

impl BaselineOrder {
    fn new() -> Self {
        BaselineOrder {
            next_check: 0,
            stretches: VecDeque::with_capacity(16),
            orders: VecDeque::with_capacity(16),
            out_stretch: 0.0,
            out_order: None,
            anchored_once: false,
            reanchors: 0,
            order_changes: 0,
            unanchored: 0,
        }
    }

    /// The input side's decision at DIT `n` of `stretch` (every [`CHECK_STRIDE`] DITs): its
    /// first order as soon as its estimates say it with confidence
    /// ([`Estimates::confident_order`]), then a correction when the mean of the trailing
    /// [`CHECK_DITS`] estimates is further from the order in force than the larger of half a
    /// fringe plus [`ORDER_HYSTERESIS`] and [`CHECK_SIGMAS`] standard errors. A correction takes
    /// effect from the slip: among the DITs not output yet, the one whose step was the largest
    /// in the slip's direction and beyond π/2 (the continuity took the wrong side of π there),
    /// else the first of them. If none of the stretch is out yet, its first order is replaced
    /// instead (a wrong anchoring, not a slip; not counted).
    fn check_order(&mut self, n: usize, stretch: Stretch, est: Estimates) {
        // The decisions every few DITs: a slip is still placed at its DIT, an anchoring comes
        // a few DITs later, both well within the lookahead.
        if n < self.next_check {
            return;
        }
        // The next check at the next multiple of the stride (or the first DIT with a phase
        // after it, when that one has none).
        self.next_check = (n / CHECK_STRIDE + 1) * CHECK_STRIDE;
        let current = self
            .orders
            .back()
            .filter(|o| o.stretch == stretch.id)
            .copied();
        let Some(current) = current else {
            let (sum, count) = est.sum(stretch, stretch.start, n);
            if let Some(order) = est.confident_order(sum, count) {
                self.orders.push_back(OrderFrom {
                    stretch: stretch.id,
                    from: stretch.start,
                    order,
                });
            }
            return;
        };
        let lo = (n + 1).saturating_sub(CHECK_DITS).max(stretch.start);
        let (sum, count) = est.sum(stretch, lo, n);
        if 2 * (count as usize) < CHECK_DITS || n < current.from + CHECK_DITS {
            return;
        }
        let mean = sum / f64::from(count);
        let threshold = (0.5 + ORDER_HYSTERESIS).max(CHECK_SIGMAS * est.standard_error(count));
        if (mean - current.order).abs() <= threshold {
            return;
        }
        let order = mean.round();
        // The first DIT not output yet: DIT n's input is followed by DIT n − POL_LOOKAHEAD's
        // output.
        let pending = n.saturating_sub(POL_LOOKAHEAD);
        if current.from == stretch.start && stretch.start >= pending {
            // Nothing of the stretch is out yet: its anchoring was wrong, not its unwrapping.
            self.orders.pop_back();
            self.orders.push_back(OrderFrom { order, ..current });
            return;
        }
        let direction = (order - current.order).signum();
        let first = pending.max(stretch.start + 1).max(current.from + 1);
        // The step into each DIT with a `u` from the previous one with a `u` (a DIT without
        // one may sit inside the slip), the largest in the slip's direction and beyond π/2;
        // without such a step, from the first DIT not output yet.
        let (mut slip, mut best) = (first, PI / 2.0);
        let mut prev = est.at(first - 1).u[est.b];
        for k in first..=n {
            let u = est.at(k).u[est.b];
            if u.is_nan() {
                continue;
            }
            let step = -direction * (u - prev);
            if step > best {
                (slip, best) = (k, step);
            }
            prev = u;
        }
        self.orders.push_back(OrderFrom {
            stretch: stretch.id,
            from: slip,
            order,
        });
    }
}

/// Streaming POL reconstruction (one instance per exposure); module documentation for the
/// algorithm.
#[derive(Debug, Clone)]
pub struct PolReconstructor {
    model: ActuatorPhaseModel,
    r_factor: f64,
    snr_threshold: f64,
    gd_window: usize,
    /// Last five piezo commands per beam (V), newest first.
    piezo_history: [[f64; PIEZO_TAPS]; N_TEL],
    /// Delay-line offsets (rad), newest first, `dl_delay + 1` entries.
    dl_history: Vec<[f64; N_TEL]>,
    /// DITs since the command history was (re)filled.
    filled: usize,
    /// Recent mean flux per beam (exponential average over DITs not dropped).
    mean_flux: [Option<f64>; N_TEL],
    lanes: Lanes,
    baselines: Vec<BaselineOrder>,
    /// The last `gd_window` total phases `u + M·act + Ref_Φ` of each baseline's open stretch
    /// (NaN for its DITs without `u`; [`Lanes`] says how many of them are in the stretch), and
    /// the slot the next DIT takes.
    window: Vec<[f64; N_BASE]>,
    window_pos: usize,
    /// The order ring: a DIT's entries stay until its output, the search for a slip looks
    /// `POL_LOOKAHEAD` back and the estimates' noise a window back. By DIT index modulo its
    /// length, a power of two.
    ring: Vec<Entries>,
    /// Actuator phase of the DITs not yet output, by DIT index modulo [`ORDER_RING`].
    actuator_ring: Vec<[f64; N_BASE]>,
    /// DITs pushed, and output.
    pushed: usize,
    output: usize,
}

/// POL and residual of one DIT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolOutput {
    /// Pseudo-open-loop phase (rad, unwrapped); NaN where the DIT is in no stretch (module
    /// documentation) or its stretch has too few order estimates to anchor it.
    pub pol: [f64; N_BASE],
    /// The modelled actuator phase `M·[FIR_piezo + FIR_DL]` subtracted (rad).
    pub actuator_phase: [f64; N_BASE],
    /// The fringe order was corrected at this DIT (within a stretch; not a first anchoring).
    pub order_changed: [bool; N_BASE],
}

impl PolReconstructor {
    /// A reconstruction with the actuator model, `R`, the S/N below which a DIT is bridged
    /// rather than trusted (`snr_gd` of the core) and the length of the group-delay average
    /// (`averaging.group_delay`, 40 DIT).
    pub fn new(
        model: ActuatorPhaseModel,
        r_factor: f64,
        snr_threshold: f64,
        gd_window: usize,
    ) -> Self {
        let n = model.dl_delay + 1;
        let gd_window = gd_window.max(1);
        let ring = ORDER_RING.max((POL_LOOKAHEAD + CHECK_DITS + gd_window + 2).next_power_of_two());
        PolReconstructor {
            model,
            r_factor,
            snr_threshold,
            gd_window,
            piezo_history: [[0.0; PIEZO_TAPS]; N_TEL],
            dl_history: vec![[0.0; N_TEL]; n],
            filled: 0,
            mean_flux: [None; N_TEL],
            lanes: Lanes::new(),
            baselines: (0..N_BASE).map(|_| BaselineOrder::new()).collect(),
            window: vec![[0.0; N_BASE]; gd_window],
            window_pos: 0,
            ring: vec![Entries::NONE; ring],
            actuator_ring: vec![[0.0; N_BASE]; ORDER_RING],
            pushed: 0,
            output: 0,
        }
    }

    /// Anchorings of a stretch's fringe order after the first one, per baseline.
    pub fn reanchors(&self) -> [u32; N_BASE] {
        std::array::from_fn(|b| self.baselines[b].reanchors)
    }

    /// DITs without a POL per baseline, by cause (counted as they are output).
    pub fn missing(&self) -> [PolMissing; N_BASE] {
        std::array::from_fn(|b| PolMissing {
            unusable: self.lanes.unusable[b] as u64,
            out_of_reach: self.lanes.out_of_reach[b] as u64,
            unanchored: self.baselines[b].unanchored,
        })
    }

    /// Corrections of the fringe order within a stretch, per baseline.
    pub fn order_changes(&self) -> [u32; N_BASE] {
        std::array::from_fn(|b| self.baselines[b].order_changes)
    }

    /// The next DIT; returns the POL of the DIT pushed [`POL_LOOKAHEAD`] DITs before it, once
    /// there is one ([`PolReconstructor::flush`] gives the last ones).
    pub fn push(&mut self, x: &PolInput) -> Option<PolOutput> {
        self.input(x);
        if self.pushed > POL_LOOKAHEAD {
            Some(self.output_next())
        } else {
            None
        }
    }

    /// After the last DIT: the POL of the next DIT not yet output, in order, until none is left.
    pub fn flush(&mut self) -> Option<PolOutput> {
        (self.output < self.pushed).then(|| self.output_next())
    }

    fn input(&mut self, x: &PolInput) {
        let n = self.pushed;
        self.pushed += 1;
        let rad_per_m = 2.0 * PI / (self.model.lambda0_um * 1e-6);
        // The delay lines of this DIT enter the history first: the phase sees DL_{n−d}.
        let nd = self.dl_history.len();
        self.dl_history.copy_within(0..nd - 1, 1);
        self.dl_history[0] = x.dl_m.map(|d| d * rad_per_m);
        let dl = self.dl_history[self.model.dl_delay];
        // The piezo FIR sees the commands of the previous DITs.
        let mut beam = [0.0; N_TEL];
        for t in 0..N_TEL {
            let fir: f64 = self.model.piezo_taps[t]
                .iter()
                .zip(self.piezo_history[t].iter())
                .map(|(a, u)| a * u)
                .sum();
            beam[t] = fir + dl[t];
        }
        let actuator_phase = pistons_to_opd(&beam);
        self.actuator_ring[n % ORDER_RING] = actuator_phase;
        let mut beam_ok = [true; N_TEL];
        for t in 0..N_TEL {
            let f = x.flux[t];
            match self.mean_flux[t] {
                // A NaN flux counts as a drop.
                Some(m) if f.is_nan() || f < FLUX_DROP_FRACTION * m => beam_ok[t] = false,
                Some(m) => self.mean_flux[t] = Some(m + FLUX_EMA_WEIGHT * (f - m)),
                None if f.is_finite() && f > 0.0 => self.mean_flux[t] = Some(f),
                None => beam_ok[t] = false,
            }
        }
        let dropped = crate::geometry::BASELINES.map(|(i, j)| !(beam_ok[i] && beam_ok[j]));
        let slot = self.window_pos;
        self.window_pos = if slot + 1 == self.gd_window {
            0
        } else {
            slot + 1
        };
        let mask = self.ring.len() - 1;
        let a_window_ago = self.ring[n.wrapping_sub(self.gd_window) & mask].a;
        let step = step_lanes(
            &mut self.lanes,
            &mut self.window[slot],
            &mut self.ring[n & mask],
            &a_window_ago,
            x,
            &actuator_phase,
            &dropped,
            LaneDit {
                n: n as f64,
                inputs_ok: self.filled >= PIEZO_TAPS && !x.after_gap,
                snr_threshold: self.snr_threshold,
                r_factor: self.r_factor,
                gd_window: self.gd_window as f64,
            },
        );
        for b in 0..N_BASE {
            if step.new_stretch[b] {
                let stretches = &mut self.baselines[b].stretches;
                // The stretch before is closed: its last DIT with a `u` is final.
                if let Some(s) = stretches.back_mut() {
                    s.last = step.prev_last[b] as usize;
                }
                stretches.push_back(Stretch {
                    id: self.lanes.open_id[b],
                    start: n,
                    last: n,
                });
            }
            if step.has_u[b] && n >= self.baselines[b].next_check {
                let stretch = Stretch {
                    id: self.lanes.open_id[b],
                    start: self.lanes.open_start[b] as usize,
                    last: n,
                };
                let est = Estimates::of(&self.ring, &self.lanes, b, self.gd_window);
                self.baselines[b].check_order(n, stretch, est);
            }
        }
        match x.piezo_volts {
            // A row whose commands are not all finite is no command: as a missing row.
            Some(v) if v.iter().all(|u| u.is_finite()) => {
                for t in 0..N_TEL {
                    let h = &mut self.piezo_history[t];
                    h.copy_within(0..PIEZO_TAPS - 1, 1);
                    h[0] = v[t];
                }
                self.filled += 1;
            }
            _ => {
                self.filled = 0;
                self.piezo_history = [[0.0; PIEZO_TAPS]; N_TEL];
            }
        }
    }

    /// The POL of DIT `self.output`: the order the input side decided for it since.
    fn output_next(&mut self) -> PolOutput {
        let m = self.output;
        self.output += 1;
        let mut pol = [f64::NAN; N_BASE];
        let mut order_changed = [false; N_BASE];
        let entries = self.ring[m & (self.ring.len() - 1)];
        for b in 0..N_BASE {
            let (u, id) = (entries.u[b], entries.stretch[b]);
            let lanes = &self.lanes;
            let st = &mut self.baselines[b];
            // The common case: the stretch and the order of the previous output, and no order
            // decided since that takes over at this DIT.
            if let Some(k) = st.out_order {
                if u.is_finite()
                    && id == st.out_stretch
                    && st
                        .orders
                        .get(1)
                        .is_none_or(|o| o.stretch != id || o.from > m)
                {
                    pol[b] = u + 2.0 * PI * k;
                    continue;
                }
            }
            // The open stretch's last DIT is in the lanes.
            let last = |s: &Stretch| {
                if s.id == lanes.open_id[b] {
                    lanes.open_last[b] as usize
                } else {
                    s.last
                }
            };
            while st.stretches.front().is_some_and(|s| last(s) < m) {
                st.stretches.pop_front();
            }
            if u.is_nan() {
                continue;
            }
            let Some(stretch) = st
                .stretches
                .front()
                .filter(|s| s.id == id)
                .map(|s| Stretch {
                    last: last(s),
                    ..*s
                })
            else {
                continue;
            };
            // The orders of earlier stretches, and those superseded at this DIT, are done.
            while st.orders.front().is_some_and(|o| o.stretch < stretch.id)
                || st
                    .orders
                    .get(1)
                    .is_some_and(|o| o.stretch == stretch.id && o.from <= m)
            {
                st.orders.pop_front();
            }
            if st.orders.front().is_none_or(|o| o.stretch != stretch.id) {
                let est = Estimates::of(&self.ring, lanes, b, self.gd_window);
                // Not anchored by the input side yet: the estimates the stretch has by now (a
                // later stretch may have lowered their noise since) may say it with
                // confidence.
                let (sum, count) = est.sum(stretch, stretch.start, stretch.last);
                if let Some(order) = est.confident_order(sum, count) {
                    st.orders.push_front(OrderFrom {
                        stretch: stretch.id,
                        from: stretch.start,
                        order,
                    });
                }
            }
            let order = st
                .orders
                .front()
                .filter(|o| o.stretch == stretch.id)
                .map(|o| o.order);
            if st.out_stretch != stretch.id {
                st.out_stretch = stretch.id;
                st.out_order = None;
            }
            match (st.out_order, order) {
                (None, Some(_)) => {
                    if st.anchored_once {
                        st.reanchors += 1;
                    }
                    st.anchored_once = true;
                }
                (Some(a), Some(k)) if a != k => {
                    st.order_changes += 1;
                    order_changed[b] = true;
                }
                _ => {}
            }
            st.out_order = order;
            match order {
                Some(k) => pol[b] = u + 2.0 * PI * k,
                None => st.unanchored += 1,
            }
        }
        PolOutput {
            pol,
            actuator_phase: self.actuator_ring[m % ORDER_RING],
            order_changed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::wrap;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    /// The vectorisable wrap gives the same bits as `geometry::wrap`, at the seams of its
    /// branches too.
    #[test]
    fn wrap_x2_is_wrap_bit_for_bit() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut xs = vec![
            0.0,
            -0.0,
            PI,
            -PI,
            TAU,
            -TAU,
            3.0 * PI,
            -3.0 * PI,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e300,
        ];
        for k in -40..=40 {
            let c = f64::from(k) * PI;
            xs.extend([c, c.next_up(), c.next_down()]);
        }
        xs.extend((0..100_000).map(|_| rng.random_range(-1e3..1e3)));
        for x in xs {
            let lanes = wrap_x2(f64x2::new([x, -x])).to_array();
            assert_eq!(lanes[0].to_bits(), wrap(x).to_bits(), "wrap({x:e})");
            assert_eq!(lanes[1].to_bits(), wrap(-x).to_bits(), "wrap({:e})", -x);
        }
    }

    fn model() -> ActuatorPhaseModel {
        ActuatorPhaseModel {
            piezo_taps: [[0.5, 4.0, 8.0, 4.0, 1.0]; N_TEL],
            dl_delay: 2,
            lambda0_um: 2.2,
        }
    }

    /// Every output of `inputs`, in DIT order (the delayed ones and the flushed ones).
    fn outputs(rec: &mut PolReconstructor, inputs: &[PolInput]) -> Vec<PolOutput> {
        let mut out: Vec<PolOutput> = inputs.iter().filter_map(|x| rec.push(x)).collect();
        while let Some(o) = rec.flush() {
            out.push(o);
        }
        assert_eq!(out.len(), inputs.len());
        out
    }

    /// A closed loop in the phase domain: the atmosphere drifts by many fringes, the
    /// "controller" is a crude proportional command with 2π jumps; Φ = atm + actuators wrapped.
    /// `change` alters what the reconstruction is given at a DIT (the loop itself runs on).
    /// Returns the POL per DIT and the true atmospheric OPD (rad).
    fn closed_loop(
        rec: &mut PolReconstructor,
        n_dits: usize,
        change: impl Fn(usize, &mut PolInput),
    ) -> Vec<([f64; N_BASE], [f64; N_BASE])> {
        closed_loop_with_jump(rec, n_dits, (0, 0, 0.0), change)
    }

    /// [`closed_loop`] whose atmosphere jumps by `size` rad on `beam` at DIT `at` (`jump` =
    /// (at, beam, size)): faster than any unwrapping can follow when `size` is beyond π.
    fn closed_loop_with_jump(
        rec: &mut PolReconstructor,
        n_dits: usize,
        jump: (usize, usize, f64),
        change: impl Fn(usize, &mut PolInput),
    ) -> Vec<([f64; N_BASE], [f64; N_BASE])> {
        let m = model();
        let g = 17.5;
        let mut volts = [0.0; N_TEL];
        let mut hist = [[0.0; PIEZO_TAPS]; N_TEL];
        let mut dl_hist = [[0.0; N_TEL]; 3];
        let mut dl = [0.0; N_TEL];
        let rad_per_m = 2.0 * PI / 2.2e-6;
        let mut inputs = Vec::with_capacity(n_dits);
        let mut truth = Vec::with_capacity(n_dits);
        for n in 0..n_dits {
            let t = n as f64 / 909.0;
            let mut atm_p = [
                0.0,
                8.0 * (0.7 * t).sin() + 3.0 * t,
                -5.0 * (1.3 * t).cos(),
                2.0 * t * t,
            ];
            if n >= jump.0 {
                atm_p[jump.1] += jump.2;
            }
            // The delay lines move first (offload of the previous command); the phase sees them
            // `dl_delay` DITs later, the piezo through its taps.
            for b in 0..N_TEL {
                dl[b] += 1e-3 * volts[b] * g / rad_per_m;
            }
            dl_hist.copy_within(0..2, 1);
            dl_hist[0] = dl.map(|d| d * rad_per_m);
            let mut act = [0.0; N_TEL];
            for b in 0..N_TEL {
                act[b] = m.piezo_taps[b]
                    .iter()
                    .zip(hist[b].iter())
                    .map(|(a, u)| a * u)
                    .sum::<f64>()
                    + dl_hist[2][b];
            }
            let total: [f64; N_TEL] = std::array::from_fn(|b| atm_p[b] + act[b]);
            let opd = pistons_to_opd(&total);
            let phi = opd.map(wrap);
            // Commands: cancel the atmosphere roughly, with 2π jumps every 500 DITs.
            for b in 0..N_TEL {
                let jump = if n % 500 == 250 { 2.0 * PI } else { 0.0 };
                volts[b] = (-atm_p[b] + jump - dl_hist[0][b]) / g;
            }
            let mut x = PolInput {
                phi,
                var_phi: [1e-3; N_BASE],
                ref_phi: [0.0; N_BASE],
                psi: opd.map(|o| o / 23.5),
                psi_valid: true,
                snr: [30.0; N_BASE],
                piezo_volts: Some(volts),
                dl_m: dl,
                after_gap: false,
                flux: [1000.0; N_TEL],
            };
            change(n, &mut x);
            inputs.push(x);
            truth.push(pistons_to_opd(&atm_p));
            for b in 0..N_TEL {
                hist[b].copy_within(0..PIEZO_TAPS - 1, 1);
                hist[b][0] = volts[b];
            }
        }
        outputs(rec, &inputs)
            .into_iter()
            .map(|o| o.pol)
            .zip(truth)
            .collect()
    }

    /// The whole-fringe offset of the POL from the truth at DIT n (NaN where there is no POL),
    /// asserting that it is a whole number of fringes.
    fn fringes_off(pol: f64, truth: f64, what: &str) -> f64 {
        let k = (pol - truth) / (2.0 * PI);
        assert!(
            pol.is_nan() || (k - k.round()).abs() < 1e-6,
            "{what}: off by {k} fringes"
        );
        k.round()
    }

    /// POL must give back the atmosphere exactly (the truth's R·Ψ has no noise), from the first
    /// DIT with five commands in the piezo history: the order is anchored with later DITs.
    #[test]
    fn pol_recovers_a_drifting_atmosphere_through_jumps() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        for (n, (pol, truth)) in closed_loop(&mut rec, 3000, |_, _| {}).iter().enumerate() {
            if n < PIEZO_TAPS {
                assert!(pol.iter().all(|p| p.is_nan()), "DIT {n}");
                continue;
            }
            for b in 0..N_BASE {
                assert!(
                    (pol[b] - truth[b]).abs() < 1e-9,
                    "DIT {n} baseline {b}: {} vs {}",
                    pol[b],
                    truth[b]
                );
            }
        }
        assert_eq!(rec.reanchors(), [0; N_BASE]);
        assert_eq!(rec.order_changes(), [0; N_BASE]);
    }

    /// NaN recorded commands (10 rows of `PIEZO_DL_OFFSET`) and NaN delay-line positions (3
    /// rows of `VLTI_DL_OFFSET`) end the stretch as a missing row does — and only for as long
    /// as the piezo history needs to refill: the POL is back, re-anchored, 5 DITs (+ the DL
    /// delay) after them and equals the atmosphere again.
    #[test]
    fn nan_commands_lose_the_order_for_a_while_only() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let out = closed_loop(&mut rec, 3000, |n, x| {
            if (1000..1010).contains(&n) {
                x.piezo_volts = Some([f64::NAN, 0.0, 0.0, 0.0]);
            }
            if (2000..2003).contains(&n) {
                x.dl_m[2] = f64::NAN;
            }
        });
        let back = |from: usize| {
            (from..out.len())
                .find(|&n| out[n].0.iter().all(|p| p.is_finite()))
                .unwrap_or_else(|| panic!("the POL never came back after DIT {from}"))
        };
        assert!(out[1005].0.iter().any(|p| p.is_nan()));
        assert!(back(1010) <= 1010 + PIEZO_TAPS, "back at {}", back(1010));
        assert!(out[2004].0.iter().any(|p| p.is_nan()));
        assert!(back(2003) <= 2003 + 3, "back at {}", back(2003));
        for (n, (pol, truth)) in out.iter().enumerate() {
            for b in 0..N_BASE {
                let k = fringes_off(pol[b], truth[b], &format!("DIT {n} baseline {b}"));
                assert!(
                    k.is_nan() || k == 0.0,
                    "DIT {n} baseline {b}: {k} fringes off"
                );
            }
        }
        assert!(rec.reanchors().iter().all(|&r| r >= 1));
    }

    /// A jump of 4 rad of beam 2's atmosphere in one DIT (a vibration burst): no unwrapping
    /// can tell it from −2.28 rad, and baselines 12, 23 and 24 slip by a fringe. The order
    /// check finds it with later DITs and corrects the order from the slip on (the DITs after
    /// it have not been output yet): no DIT is off, one change is counted on each of the three,
    /// the other baselines are untouched.
    #[test]
    fn a_slip_of_the_continuity_is_corrected_and_counted() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let out = closed_loop_with_jump(&mut rec, 3000, (1500, 1, 4.0), |_, _| {});
        for (n, (p, t)) in out.iter().enumerate().skip(PIEZO_TAPS) {
            for b in 0..N_BASE {
                assert_eq!(fringes_off(p[b], t[b], "POL"), 0.0, "DIT {n} baseline {b}");
            }
        }
        // The changes counted are the proof that the continuity slipped.
        assert_eq!(rec.order_changes(), [1, 0, 0, 1, 1, 0]);
    }

    /// A slip found later than the output delay allows (here: Ψ says nothing for 400 DITs
    /// after it) is corrected from the first DIT not yet output. With the estimates back at
    /// DIT s + 400 the trailing window holds enough of them (half of [`CHECK_DITS`]) at
    /// s + 400 + 63, checked at the next multiple of [`CHECK_STRIDE`], and the first DIT not
    /// output then is `POL_LOOKAHEAD` before it: the DITs from s to there are a fringe off,
    /// none after.
    #[test]
    fn a_slip_found_late_is_corrected_from_the_next_output() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let s = 1500;
        let out = closed_loop_with_jump(&mut rec, 3000, (s, 1, 4.0), |n, x| {
            if (s..s + 400).contains(&n) {
                x.psi_valid = false;
            }
        });
        let off: Vec<f64> = (PIEZO_TAPS..3000)
            .map(|n| fringes_off(out[n].0[0], out[n].1[0], &format!("DIT {n}")))
            .collect();
        let wrong: Vec<usize> = (0..off.len())
            .filter(|&i| off[i] != 0.0)
            .map(|i| i + PIEZO_TAPS)
            .collect();
        // The order is checked on DITs that are multiples of CHECK_STRIDE.
        let detected = (s + 400 + CHECK_DITS / 2 - 1).next_multiple_of(CHECK_STRIDE);
        let expected: Vec<usize> = (s..detected - POL_LOOKAHEAD).collect();
        assert_eq!(wrong, expected);
        assert_eq!(rec.order_changes(), [1, 0, 0, 1, 1, 0]);
    }

    /// R·Ψ with the noise of S/N ≈ 3 (1.8 rad RMS per 40-DIT window, correlated over the
    /// window as a running mean is), and the S/N the inputs report saying so: over 30 s at
    /// 909 Hz, three seeds, no order change and no fringe error; the first DITs wait for a
    /// confident anchoring (at least 95 % of the DITs have a POL).
    #[test]
    fn a_noisy_group_delay_does_not_move_the_order() {
        for seed in 1..=3 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            // A 40-DIT running mean of white noise of σ√40 has σ per window.
            let sigma_psi = 1.8 / 23.5;
            let n = 27_270;
            let white: Vec<[f64; N_BASE]> = (0..n + 40)
                .map(|_| {
                    std::array::from_fn(|_| {
                        sigma_psi * 40f64.sqrt() * rng.sample::<f64, _>(StandardNormal)
                    })
                })
                .collect();
            let noise: Vec<[f64; N_BASE]> = (0..n)
                .map(|k| {
                    std::array::from_fn(|b| {
                        white[k..k + 40].iter().map(|w| w[b]).sum::<f64>() / 40.0
                    })
                })
                .collect();
            let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
            let out = closed_loop(&mut rec, n, |k, x| {
                x.snr = [3.0; N_BASE];
                x.var_phi = [1.0 / 9.0; N_BASE];
                for b in 0..N_BASE {
                    x.psi[b] += noise[k][b];
                }
            });
            let mut with_pol = 0;
            for (k, (pol, truth)) in out.iter().enumerate().skip(PIEZO_TAPS) {
                for b in 0..N_BASE {
                    let f = fringes_off(pol[b], truth[b], &format!("DIT {k} baseline {b}"));
                    assert!(
                        f == 0.0 || f.is_nan(),
                        "seed {seed} DIT {k} baseline {b}: {f}"
                    );
                    with_pol += usize::from(f == 0.0);
                }
            }
            assert!(
                with_pol as f64 >= 0.95 * (N_BASE * n) as f64,
                "seed {seed}: POL on {with_pol} of {} DITs",
                N_BASE * n
            );
            assert_eq!(rec.order_changes(), [0; N_BASE], "seed {seed}");
        }
    }

    /// DITs below the S/N threshold with a small phase variance are bridged (they have a POL,
    /// no re-anchoring); one whose variance puts it out of reach of the last good DIT has none,
    /// but the stretch goes on; more than [`MAX_BRIDGE_DITS`] of them end it, and the POL comes
    /// back re-anchored.
    #[test]
    fn low_snr_dits_are_bridged_while_the_step_is_safe() {
        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let out = closed_loop(&mut rec, 3000, |n, x| {
            if n % 50 == 7 && n > 100 {
                // S/N 1.8, Var Φ = 0.3 rad²: 3·√(0.3 + 0.001 + q) < π.
                x.snr = [1.8; N_BASE];
                x.var_phi = [0.3; N_BASE];
            }
            if n == 1000 {
                // Var Φ = 1.5 rad²: 3σ > π, out of reach.
                x.snr = [0.8; N_BASE];
                x.var_phi = [1.5; N_BASE];
            }
        });
        for (n, (pol, truth)) in out.iter().enumerate().skip(PIEZO_TAPS) {
            for b in 0..N_BASE {
                if n == 1000 {
                    assert!(pol[b].is_nan());
                } else {
                    assert!((pol[b] - truth[b]).abs() < 1e-9, "DIT {n} baseline {b}");
                }
            }
        }
        assert_eq!(rec.reanchors(), [0; N_BASE]);

        let mut rec = PolReconstructor::new(model(), 23.5, 2.0, 40);
        let out = closed_loop(&mut rec, 3000, |n, x| {
            if (1000..1000 + MAX_BRIDGE_DITS + 1).contains(&n) {
                x.snr = [0.8; N_BASE];
                x.var_phi = [1.5; N_BASE];
            }
        });
        let after = 1000 + MAX_BRIDGE_DITS + 1;
        assert!(out[after - 1].0.iter().all(|p| p.is_nan()));
        for (n, (pol, truth)) in out.iter().enumerate().skip(after) {
            for b in 0..N_BASE {
                assert!((pol[b] - truth[b]).abs() < 1e-9, "DIT {n} baseline {b}");
            }
        }
        assert_eq!(rec.reanchors(), [1; N_BASE]);
    }

    /// After a gap the order is anchored again with the group delay of the DITs after it.
    #[test]
    fn reanchors_with_the_group_delay_after_a_gap() {
        let m = ActuatorPhaseModel {
            piezo_taps: [[0.0; PIEZO_TAPS]; N_TEL],
            dl_delay: 0,
            lambda0_um: 2.2,
        };
        let mut rec = PolReconstructor::new(m, 23.5, 2.0, 40);
        let x = PolInput {
            phi: [0.0; N_BASE],
            var_phi: [1e-3; N_BASE],
            ref_phi: [0.0; N_BASE],
            psi: [0.0; N_BASE],
            psi_valid: true,
            snr: [30.0; N_BASE],
            piezo_volts: Some([0.0; N_TEL]),
            dl_m: [0.0; N_TEL],
            after_gap: false,
            flux: [1000.0; N_TEL],
        };
        // During the gap the phase moved by 3 fringes + 0.4 rad; Ψ says so once its window
        // holds only DITs after the gap.
        let true_phase = 3.0 * 2.0 * PI + 0.4;
        let mut after = x;
        after.phi = [wrap(true_phase); N_BASE];
        after.psi = [true_phase / 23.5 + 0.02; N_BASE];
        let mut inputs = vec![x; 300];
        inputs.push(PolInput {
            after_gap: true,
            ..after
        });
        inputs.extend(std::iter::repeat_n(after, 300));
        let out = outputs(&mut rec, &inputs);
        assert!(out[299].pol.iter().all(|p| p.abs() < 1e-12));
        assert!(
            out[300].pol.iter().all(|p| p.is_nan()),
            "the DIT after the gap"
        );
        for b in 0..N_BASE {
            assert!(
                (out[301].pol[b] - true_phase).abs() < 1e-12,
                "{}",
                out[301].pol[b]
            );
        }
        assert_eq!(rec.reanchors(), [1; N_BASE]);
    }
}
