//! The allocator policy of the `fleetgeom` binary. A batch job allocates
//! and frees buffers of many megabytes run after run; glibc's default hands
//! each one back to the kernel on free and gets fresh pages for the next,
//! which the kernel must fault in and zero: for a filter bank that costs
//! about as much as the filtering. Keeping freed memory in the process (up
//! to the job's peak, which it reaches anyway) removes that cost.

/// Blocks up to this size come from the heap, not from their own mapping
/// (glibc's largest allowed value on 64-bit systems).
const MMAP_THRESHOLD: i32 = 32 << 20;

/// Free memory at the top of the heap is returned only beyond this much.
const TRIM_THRESHOLD: i32 = 1 << 30;

/// Applies the policy to this process (glibc on Linux; elsewhere a no-op).
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called
    // before any thread exists, and a refused value leaves the default.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}

/// The same policy as environment variables, which glibc reads when a
/// process starts: benchmark peers run under it too, so that both sides of
/// a comparison allocate alike.
pub fn env() -> [(&'static str, String); 2] {
    [
        ("MALLOC_MMAP_THRESHOLD_", MMAP_THRESHOLD.to_string()),
        ("MALLOC_TRIM_THRESHOLD_", TRIM_THRESHOLD.to_string()),
    ]
}
