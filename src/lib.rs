//! `gravity-ft`: offline data reduction and analysis for the VLTI GRAVITY fringe tracker.
//!
//! The system is the one of Lacour et al. (2019), "The GRAVITY fringe tracker"; equation names in
//! the documentation are the paper's `\label`s. The layering follows DESIGN.md §2:
//!
//! - [`geometry`]: baselines, triangles, `M`, `M†`, reference vectors, region names;
//! - [`config`]: the typed configuration with the paper's defaults;
//! - [`instrument`]: what the core must know of the instrument (wavelengths, regions, P2VM, dark);
//! - [`rt`]: the pure, allocation-free real-time core, `Core::step(&Frame) -> Telemetry`;
//! - [`ident`]: identification (Riccati / asymptotic Kalman gain, AR models, piezo FIR);
//! - [`sensitivity`]: photons per DIT and S/N from a K magnitude;
//! - [`replay`]: recorded frames through the core, POL and what the products are made of;
//! - `products` (feature `products`): what `replay`, `fit-atmosphere` and `identify-piezo` write, as jobs;
//! - `batch` (feature `batch`): nights, folders and archives — plans, shards, locks, manifest;
//! - [`sim`]: the plant (true actuators) and frame synthesis shared by the simulator and tests.

// The numerical code indexes parallel arrays by the paper's subscripts (beam t, baseline b,
// output r); iterator chains over four arrays at once would hide the equations.
#![allow(clippy::needless_range_loop)]

pub mod analysis;
pub mod astro;
#[cfg(feature = "batch")]
pub mod batch;
pub mod calib;
pub mod config;
pub mod geometry;
pub mod ident;
pub mod instrument;
pub mod io;
pub mod lanes;
pub mod plot;
pub mod prefetch;
#[cfg(feature = "products")]
pub mod products;
pub mod replay;
#[cfg(feature = "report")]
pub mod report;
pub mod rt;
pub mod sensitivity;
pub mod sim;
