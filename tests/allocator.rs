//! The process keeps freed heap memory for the next query (`cli::retain_freed_memory`): a
//! query-sized buffer allocated again after it is freed costs no page faults.
#![cfg(all(target_os = "linux", target_env = "gnu"))]

fn minor_faults() -> i64 {
    // SAFETY: getrusage writes into the zeroed struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    assert_eq!(unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) }, 0);
    u.ru_minflt
}

/// Allocates `bytes`, writes one byte per page and frees it.
fn touch(bytes: usize) {
    let mut v = vec![0u8; bytes];
    for i in (0..bytes).step_by(4096) {
        v[i] = 1;
    }
    std::hint::black_box(&v);
}

#[test]
fn a_freed_query_sized_buffer_is_reused_without_page_faults() {
    // glibc's own default maps a buffer this large afresh each time (its dynamic threshold stops
    // at 32 MiB), so the second pass would fault on each of its 12,288 pages.
    const BYTES: usize = 48 << 20;
    sensloc::cli::retain_freed_memory();
    touch(BYTES);
    let before = minor_faults();
    touch(BYTES);
    let faults = minor_faults() - before;
    assert!(faults < 500, "{faults} page faults allocating {} MiB a second time", BYTES >> 20);
}
