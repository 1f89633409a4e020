//! Analysis of pseudo-open-loop and residual phases (DESIGN.md §2 "analysis", §5).
//!
//! - [`psd`]: Welch power spectral density (the numbers of `scipy.signal.welch`), the reverse
//!   cumulative RMS of Fig. "fig:PSDgc" and the low-frequency power-law fit (the paper's
//!   `1·f⁻²` µm²/Hz below 10 Hz).

pub mod psd;
