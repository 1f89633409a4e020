//! Software prefetch: the threads of a replay hand each other blocks of DITs that the
//! producer's core has just written, and the consumer otherwise waits on each cache line as it
//! first reads it (seen with `perf annotate` on `Controller::control`: a third of its samples sat
//! on the first loads of the handed-over estimates). Asking for a later DIT's lines while the
//! current one is worked on hides that wait. A hint only: nothing is read, no result changes.

/// Asks the processor to bring every cache line of `values` into its caches (a hint: nothing
/// is read, and nothing happens on processors without the instruction).
#[inline(always)]
pub fn prefetch<T>(values: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let first = values.as_ptr().cast::<i8>();
        for offset in (0..std::mem::size_of_val(values)).step_by(64) {
            // SAFETY: SSE is part of every x86-64 processor, and a prefetch neither reads
            // nor faults, whatever the address (these are inside `values`).
            unsafe { _mm_prefetch::<_MM_HINT_T0>(first.wrapping_add(offset)) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = values;
}
