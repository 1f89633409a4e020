//! Identification: the models the real-time core runs with.
//!
//! - [`ar`]: AR(30) companion matrices `A_V` (Sect. "sec:eqState");
//! - [`riccati`]: the discrete algebraic Riccati equation and the asymptotic Kalman gain
//!   (Sect. "sec:kalFilter");
//! - [`gd_loop`]: the linear model of the group-delay loop, its Bode curve and cut-off;
//! - [`piezo`]: the 5-tap piezo FIR of Table "tb:gain", its frequency response and −90° frequency.

pub mod ar;
pub mod ar_fit;
pub mod atmosphere_fit;
pub mod gd_loop;
pub mod piezo;
pub mod piezo_fit;
pub mod riccati;
