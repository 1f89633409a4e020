//! AFL++ harness: `toml` of `targets.rs` (fuzz/README.md).

fn main() {
    afl::fuzz!(|data: &[u8]| {
        gravity_ft_fuzz::targets::run("toml", data);
    });
}
