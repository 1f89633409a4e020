//! Analysis of pseudo-open-loop and residual phases (DESIGN.md §2 "analysis", §5).
//!
//! - [`psd`]: Welch power spectral density (the numbers of `scipy.signal.welch`), the reverse
//!   cumulative RMS of Fig. "fig:PSDgc" and the low-frequency power-law fit (the paper's
//!   `1·f⁻²` µm²/Hz below 10 Hz).
//! - [`residuals`]: the residual tables of `replay` per baseline and window (RMS raw and
//!   noise-subtracted, median S/N, tracking ratio, fringe jumps, drop-outs, contrast loss, POL
//!   PSD power law, rejection cut-off) in bounded memory.
//! - [`pol`]: the pseudo-open-loop phase, its fringe order checked against the group delay.
//! - [`set_point`]: the recorded loop's science frames (from `STEPS`) and its residual.
//! - [`rerun`]: the closed loop re-run on the reconstructed POL disturbance with another
//!   phase-delay controller (`replay --controller`), and the residual it reaches.

pub mod debias;
pub mod pol;
pub mod psd;
pub mod rerun;
pub mod residuals;
pub mod set_point;
