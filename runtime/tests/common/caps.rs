//! Dropping a capability from the calling thread, to test the refusals an unprivileged
//! caller gets (capabilities are per thread on Linux, and threads it spawns inherit
//! them). `#[path]`-included by the tests that need it and by `rt.rs`'s unit tests.

/// Drops `capability` (e.g. 23, CAP_SYS_NICE) from the calling thread's effective set.
pub fn drop_effective_capability(capability: u32) {
    #[repr(C)]
    struct Header {
        version: u32,
        pid: i32,
    }
    #[repr(C)]
    #[derive(Clone, Copy, Default)]
    struct Data {
        effective: u32,
        permitted: u32,
        inheritable: u32,
    }
    const VERSION_3: u32 = 0x2008_0522;
    let mut header = Header {
        version: VERSION_3,
        pid: 0,
    };
    let mut data = [Data::default(); 2];
    // SAFETY: capget/capset with a v3 header and two data structs, as the ABI requires.
    unsafe {
        assert_eq!(
            libc::syscall(libc::SYS_capget, &mut header, data.as_mut_ptr()),
            0
        );
        data[(capability / 32) as usize].effective &= !(1 << (capability % 32));
        assert_eq!(
            libc::syscall(libc::SYS_capset, &mut header, data.as_ptr()),
            0
        );
    }
}

/// Runs `body` with the process's soft RLIMIT_RTPRIO at 0 (restored afterwards), so that
/// without CAP_SYS_NICE no SCHED_FIFO priority is allowed.
pub fn with_rtprio_limit_zero<T>(body: impl FnOnce() -> T) -> T {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit/setrlimit on a valid struct; lowering a soft limit and raising it
    // back to its old value (at most the hard limit) is always allowed.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_RTPRIO, &mut limit), 0);
        let lowered = libc::rlimit {
            rlim_cur: 0,
            rlim_max: limit.rlim_max,
        };
        assert_eq!(libc::setrlimit(libc::RLIMIT_RTPRIO, &lowered), 0);
    }
    let result = body();
    // SAFETY: as above.
    unsafe { libc::setrlimit(libc::RLIMIT_RTPRIO, &limit) };
    result
}
