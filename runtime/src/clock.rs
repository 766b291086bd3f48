//! The one clock of incline (a leaf: imports nothing of the crate).
//!
//! - [`monotonic_ns`]: CLOCK_MONOTONIC now, the time base of every header.
//! - [`sleep_until_ns`]: absolute sleep on that clock.
//! - [`unix_minus_monotonic_ns`]: offset to Unix time (MAVLink signing).
//! - [`Tick`]: one wake-up of a periodic schedule (made by `rt::PeriodicLoop`,
//!   recorded by `stats::LoopStats`).

/// CLOCK_MONOTONIC now, ns. The one clock of every incline timestamp (docs/design.md §5).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: ts is a valid timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until `deadline_ns` on CLOCK_MONOTONIC (absolute, so no drift), resuming
/// after signals.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: ts is valid; the remainder pointer may be null with TIMER_ABSTIME.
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

/// Unix time minus CLOCK_MONOTONIC now, ns: add it to a monotonic time stamp to get
/// Unix time (MAVLink signing time stamps must grow across runs).
pub fn unix_minus_monotonic_ns() -> u64 {
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0);
    unix.saturating_sub(monotonic_ns())
}

/// One wake-up of a periodic loop (`rt::PeriodicLoop`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Tick {
    /// The deadline this tick serves, ns (CLOCK_MONOTONIC).
    pub deadline_ns: u64,
    /// When the loop got the CPU back, ns.
    pub woke_ns: u64,
    /// `woke_ns − deadline_ns`, always below one period (see `missed`).
    pub lateness_ns: u64,
    /// Deadlines skipped before this one because the loop was more than a period late
    /// (no burst catch-up).
    pub missed: u64,
    /// Index of this tick, 0-based, counting served deadlines only.
    pub index: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_never_goes_back_and_sleep_until_reaches_the_deadline() {
        let a = monotonic_ns();
        let deadline = a + 2_000_000;
        sleep_until_ns(deadline);
        let b = monotonic_ns();
        assert!(b >= deadline, "woke {} ns early", deadline - b);
        // A deadline in the past returns at once (no wait for a wrap-around).
        sleep_until_ns(a);
        assert!(monotonic_ns() >= b);
    }

    #[test]
    fn unix_offset_turns_monotonic_into_unix_time() {
        let unix_now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64;
        let est = monotonic_ns() + unix_minus_monotonic_ns();
        // Within a second of the system clock (both read back to back).
        assert!(
            est.abs_diff(unix_now) < 1_000_000_000,
            "{est} vs {unix_now}"
        );
    }
}
