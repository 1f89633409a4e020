//! Identification: the models the real-time core runs with.
//!
//! - [`ar`]: AR(30) companion matrices `A_V` (Sect. "sec:eqState");
//! - [`riccati`]: the discrete algebraic Riccati equation and the asymptotic Kalman gain
//!   (Sect. "sec:kalFilter");
//! - [`piezo`]: the 5-tap piezo FIR of Table "tb:gain", its frequency response and −90° frequency.

pub mod ar;
pub mod piezo;
pub mod riccati;
