//! One module per subcommand: its clap `Args` and its `run` function (DESIGN.md §1).

pub mod batch;
pub mod calibrate;
pub mod extract;
pub mod fit_atmosphere;
pub mod identify_piezo;
pub mod info;
pub mod replay;
#[cfg(feature = "report")]
pub mod report;
pub mod sensitivity;
pub mod simulate;
pub mod simulate_archive;
