//! Integration tests of the real-time core in closed loop (one test crate, modules per topic).

#![allow(clippy::needless_range_loop)]

mod alloc;
mod ar_psd;
mod archive;
mod bad_input;
mod calibrate;
mod closed_loop;
mod columnar;
mod debias;
mod fit_atmosphere;
mod fits_io;
mod fuzz_regressions;
mod harness;
mod identify_piezo;
mod mcap_io;
mod oifits;
#[cfg(feature = "products")]
mod products;
mod properties;
mod psd_stream;
mod python_fits;
mod recorded_loop;
mod replay;
mod rerun;
mod residuals;
mod scratch;
mod sim_files;
mod simulator;
mod startup;
mod telescope_loss;
