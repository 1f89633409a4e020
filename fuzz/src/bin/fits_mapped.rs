//! AFL++ harness: `fits_mapped` of `targets.rs` (fuzz/README.md).

fn main() {
    afl::fuzz!(|data: &[u8]| {
        gravity_ft_fuzz::targets::run("fits_mapped", data);
    });
}
