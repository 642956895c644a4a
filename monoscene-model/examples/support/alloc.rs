//! The benchmarks' global allocator, as the `monoscene` binary has it: mimalloc, told to keep
//! freed memory for reuse.

/// The global allocator: mimalloc, which keeps freed memory for reuse (see [`keep_freed_memory`]).
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Tells mimalloc never to return freed memory to the kernel (`mi_option_purge_delay`, 15 in
/// mimalloc.h v2, set to -1): a forward or backward pass allocates and frees the same large
/// buffers layer after layer, and fresh pages cost a page fault each.
pub fn keep_freed_memory() {
    const MI_OPTION_PURGE_DELAY: i32 = 15;
    // SAFETY: sets an integer option of the allocator; valid at any time.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}
