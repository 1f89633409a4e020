//! One module per subcommand: its clap `Args` and its `run` function (DESIGN.md §1).

pub mod calibrate;
pub mod fit_atmosphere;
pub mod identify_piezo;
pub mod info;
pub mod replay;
pub mod replay_plots;
pub mod replay_products;
pub mod sensitivity;
pub mod simulate;
pub mod simulate_archive;
