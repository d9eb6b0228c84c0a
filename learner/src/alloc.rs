//! Keeps freed tensor memory in the process instead of handing it back to the kernel.
//!
//! libtorch's CPU allocator is glibc `malloc`. A train step allocates and frees many tensors of
//! tens to hundreds of MB (a 16×64 batch of 64×64 feature maps); glibc serves each of those with a
//! fresh `mmap` and unmaps it on `free`, so every step pays the kernel to zero and map the same
//! pages again (a quarter of a `size1m` CPU step went to page faults). [`keep_freed_memory`]
//! turns that off — large blocks come from the heap and the heap is never trimmed — the CPU
//! analogue of PyTorch's CUDA caching allocator. The price: the resident size stays at the
//! step's peak for the life of the process.
use std::os::raw::c_int;

// glibc's `mallopt` parameters (malloc.h).
const M_TRIM_THRESHOLD: c_int = -1;
const M_MMAP_MAX: c_int = -4;

extern "C" {
    fn mallopt(param: c_int, value: c_int) -> c_int;
}

/// What [`keep_freed_memory`] set, for reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct AllocPolicy {
    /// Large blocks come from the heap, never from a fresh `mmap`.
    pub mmap_off: bool,
    /// Freed heap memory is not returned to the kernel (below 2 GiB of free top).
    pub no_trim: bool,
}

static POLICY: std::sync::OnceLock<AllocPolicy> = std::sync::OnceLock::new();

/// Call once at start-up, before the first tensor. Returns what glibc accepted.
pub fn keep_freed_memory() -> AllocPolicy {
    *POLICY.get_or_init(|| {
        // SAFETY: mallopt only changes allocator parameters; glibc accepts it at any time.
        let mmap_off = unsafe { mallopt(M_MMAP_MAX, 0) } == 1;
        let no_trim = unsafe { mallopt(M_TRIM_THRESHOLD, c_int::MAX) } == 1;
        AllocPolicy { mmap_off, no_trim }
    })
}

/// What this process set, or glibc's defaults (both false) if [`keep_freed_memory`] never ran.
pub fn policy() -> AllocPolicy {
    POLICY.get().copied().unwrap_or(AllocPolicy { mmap_off: false, no_trim: false })
}
