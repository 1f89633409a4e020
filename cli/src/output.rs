//! Output policy of DESIGN.md §7: `--json` prints the machine-readable summary on stdout; human
//! text goes to stderr, so that stdout stays parseable whatever else is printed.

use anyhow::{Context, Result};
use serde::Serialize;
use std::io::Write;

/// Writes `summary` as pretty JSON on stdout. A failed write (closed pipe) is an error, not a
/// panic as `println!` would make it.
pub fn json<T: Serialize>(summary: &T) -> Result<()> {
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    serde_json::to_writer_pretty(&mut out, summary)
        .context("writing the JSON summary to stdout")?;
    writeln!(out).context("writing the JSON summary to stdout")?;
    out.flush().context("writing the JSON summary to stdout")
}

/// Writes human-readable text on stderr. Losing it must not turn a good result into a failure,
/// so write errors are ignored.
pub fn human(text: &str) {
    let _ = std::io::stderr().lock().write_all(text.as_bytes());
}

/// Reports an error and its causes on stderr, one per line.
pub fn error(e: &anyhow::Error) {
    let mut s = format!("error: {e}\n");
    for cause in e.chain().skip(1) {
        s.push_str(&format!("  caused by: {cause}\n"));
    }
    human(&s);
}

/// On SIGINT/SIGTERM/SIGHUP: remove the product files and folders being written
/// (`gravity_ft::io::atomic`, `gravity_ft::products::staging`), say so, exit 130. Installed once
/// per process, before any product is started (`replay` and `batch` install their own, which
/// do the same and say more).
pub fn remove_partial_products_on_interrupt() {
    let _ = ctrlc::set_handler(|| {
        // Both registries stay locked until `exit`: nothing is renamed into place meanwhile.
        let folders = gravity_ft::products::staging::remove_all_live();
        let files = gravity_ft::io::atomic::remove_all_live();
        human(&format!(
            "interrupted: {} unfinished file(s) and folder(s) removed; what was complete stays\n",
            files.removed().len() + folders.removed().len()
        ));
        std::process::exit(130);
    });
}
