//! Runs one target on files, outside AFL: `replay TARGET FILE...`, to reproduce a crash or
//! to check that a minimised corpus still runs (fuzz/README.md).

fn main() {
    let mut args = std::env::args().skip(1);
    let target = args.next().expect("usage: replay TARGET FILE...");
    for f in args {
        let data = std::fs::read(&f).expect("readable input");
        eprintln!("{target}: {f}");
        assert!(
            gravity_ft_fuzz::targets::run(&target, &data),
            "unknown target {target}"
        );
    }
}
