//! Thin OS layer for the real-time thread: monotonic clock, absolute sleep, timer slack,
//! SCHED_FIFO and mlockall.
//!
//! Owns: every `unsafe` libc call of the `melfa` module, each with its SAFETY argument. Must never
//! allocate, log, or hold any state; callers decide what a failure means (the driver warns and
//! carries on).
#![allow(unsafe_code)]

use std::io;

/// Nanoseconds on CLOCK_MONOTONIC (the same clock as `std::time::Instant` on Linux).
pub fn mono_now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec owned by this frame; CLOCK_MONOTONIC always
    // exists on Linux, so the call cannot fail with valid pointers.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

/// Sleep until the absolute CLOCK_MONOTONIC time `deadline_ns` (returns at once if it passed).
/// Absolute sleeps do not accumulate drift across cycles.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; the remainder pointer may be null for TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Lowers the calling thread's scheduling priority to nice `nice` (0 to 19; the camera threads use
/// 10). On Linux a nice value is per thread, so the rest of the process keeps its own. A
/// SCHED_FIFO thread (driver, control) outranks any nice value; when SCHED_FIFO was refused, the
/// nice value still keeps a busy encoder behind the control and driver threads' CFS share.
pub fn set_thread_nice(nice: i32) -> io::Result<()> {
    let nice = nice.clamp(0, 19);
    // SAFETY: gettid takes no arguments and touches no memory; setpriority takes plain integers
    // (PRIO_PROCESS with a thread id addresses that one thread on Linux) and touches no memory.
    let rc = unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice)
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Set the calling thread's timer slack (the kernel's default 50 µs is a large part of a
/// 3.5 ms cycle's jitter budget). Unprivileged.
pub fn set_timer_slack_ns(slack_ns: u64) -> io::Result<()> {
    // SAFETY: PR_SET_TIMERSLACK takes one unsigned long by value and touches no memory of ours.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, slack_ns as libc::c_ulong, 0, 0, 0) };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Put the calling thread under SCHED_FIFO at `priority` (1–99).
pub fn set_fifo(priority: i32) -> io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 means the calling thread; `param` is a valid sched_param for the call.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Lock all current and future pages of the process in RAM (no page faults on the cycle path).
pub fn lock_memory() -> io::Result<()> {
    // SAFETY: mlockall takes flags by value and touches no memory of ours.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Wait until `fd` is readable or `timeout_ns` elapses (ns resolution, unlike `poll`).
/// Returns `Ok(true)` when readable, `Ok(false)` on timeout or signal interruption.
pub fn wait_readable(fd: std::os::fd::RawFd, timeout_ns: u64) -> io::Result<bool> {
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: `pfd` is one valid pollfd (count 1) and `ts` a valid timespec, both owned by this
    // frame; a null signal mask keeps the thread's mask unchanged.
    let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
    if rc > 0 {
        Ok(true)
    } else if rc == 0 {
        Ok(false)
    } else {
        let e = io::Error::last_os_error();
        if e.kind() == io::ErrorKind::Interrupted {
            Ok(false)
        } else {
            Err(e)
        }
    }
}

#[cfg(test)]
mod tests {
    //! The clock is monotonic and absolute sleeps return after their deadline.
    use super::*;

    #[test]
    fn sleep_until_returns_after_the_deadline() {
        let t0 = mono_now_ns();
        let deadline = t0 + 2_000_000;
        sleep_until_ns(deadline);
        assert!(mono_now_ns() >= deadline);
        // A passed deadline returns at once and does not go backwards.
        sleep_until_ns(t0);
        assert!(mono_now_ns() >= deadline);
    }

    #[test]
    fn wait_readable_times_out_then_sees_a_datagram() {
        use std::os::fd::AsRawFd;
        let a = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let b = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        assert!(!wait_readable(a.as_raw_fd(), 1_000_000).unwrap());
        b.send_to(b"x", a.local_addr().unwrap()).unwrap();
        assert!(wait_readable(a.as_raw_fd(), 1_000_000_000).unwrap());
    }

    #[test]
    fn timer_slack_is_settable_unprivileged() {
        assert!(set_timer_slack_ns(1_000).is_ok());
    }
}
