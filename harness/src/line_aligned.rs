//! The process's global allocator: the system allocator, with every allocation of at least
//! [`MIN_SIZE`] bytes aligned to a 64-byte cache line.
//!
//! Why: the learner's buffers (parameters, Adam's moments, tapes, gradients) are `Vec`s, which
//! glibc's `malloc` aligns to 16 bytes. The kernels load 32-byte vectors at multiples of 64 bytes
//! from a buffer's start (64-wide rows, 8-output tiles), so from a 16-byte-aligned start one load
//! in four or so crosses a cache line, which costs a second load slot. With every large buffer
//! on a line boundary no vector load of a tile crosses one: measured +5–7 % updates/s on an AMD
//! Zen 2 (docs/performance.md, session 10). Alignment decides where buffers lie, never a value:
//! the digests are the same with and without it.
//!
//! Also used, through `#[path]`, by the core's profiling examples (`update_loop`,
//! `kernel_shapes`), so that they measure what `pireward` runs.

use std::alloc::{GlobalAlloc, Layout, System};

/// Allocations smaller than this keep the alignment they ask for (a cache line of slack on a
/// small allocation would waste more than it gains).
pub const MIN_SIZE: usize = 1024;

/// A cache line on x86-64 (and the alignment an AVX-512 vector needs for a line-aligned load).
pub const LINE: usize = 64;

/// [`System`] with large allocations raised to [`LINE`] alignment.
pub struct LineAligned;

/// The layout `System` is asked for: the same size, the alignment raised to [`LINE`] for large
/// allocations. A pure function of the caller's layout, so `dealloc` (and the default `realloc`,
/// which allocates, copies and deallocates through these methods) hands `System` back the layout
/// it allocated with.
fn system_layout(l: Layout) -> Layout {
    if l.size() >= MIN_SIZE && l.align() < LINE {
        // A power of two above the old alignment, and the size is unchanged: cannot fail.
        Layout::from_size_align(l.size(), LINE).unwrap_or(l)
    } else {
        l
    }
}

// SAFETY: every method forwards to `System` with `system_layout(layout)`, which has the caller's
// size and an alignment at least the caller's, so a block satisfies the caller's layout; and the
// same function of the same caller layout is used to free it, as `System` requires.
unsafe impl GlobalAlloc for LineAligned {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: as above; `layout` has a non-zero size (the caller's contract).
        unsafe { System.alloc(system_layout(layout)) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(system_layout(layout)) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `alloc`/`alloc_zeroed` with this `layout`, i.e. from `System`
        // with `system_layout(layout)`.
        unsafe { System.dealloc(ptr, system_layout(layout)) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_vectors_start_on_a_cache_line() {
        // 256 f32 and 128 f64 are MIN_SIZE bytes, the smallest allocation that is aligned.
        for n in [256usize, 257, 1000, 4096, 8192 + 3, 100_000] {
            let v = vec![0.0f64; n];
            assert_eq!(v.as_ptr() as usize % LINE, 0, "a {n}-element Vec<f64>");
            let w: Vec<f32> = (0..n).map(|i| i as f32).collect();
            assert_eq!(w.as_ptr() as usize % LINE, 0, "a {n}-element Vec<f32>");
        }
    }

    #[test]
    fn growing_a_vector_keeps_its_alignment_and_contents() {
        let mut v: Vec<f64> = Vec::new();
        for i in 0..50_000 {
            v.push(i as f64);
            if v.capacity() * 8 >= MIN_SIZE {
                assert_eq!(v.as_ptr() as usize % LINE, 0, "capacity {}", v.capacity());
            }
        }
        assert!(v.iter().enumerate().all(|(i, &x)| x == i as f64));
        v.truncate(10);
        v.shrink_to_fit();
        assert_eq!(v, (0..10).map(|i| i as f64).collect::<Vec<_>>());
    }

    #[test]
    fn small_and_over_aligned_layouts_are_left_alone() {
        assert_eq!(system_layout(Layout::from_size_align(64, 8).unwrap()).align(), 8);
        assert_eq!(system_layout(Layout::from_size_align(4096, 8).unwrap()).align(), LINE);
        assert_eq!(system_layout(Layout::from_size_align(4096, 4096).unwrap()).align(), 4096);
        assert_eq!(system_layout(Layout::from_size_align(4096, 4096).unwrap()).size(), 4096);
    }
}
