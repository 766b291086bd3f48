//! Scheduling of the calling thread (a leaf: imports nothing of the crate).
//!
//! - [`pin_to_cpu`], [`demote_current_thread`]: affinity and policy changes.
//! - [`current_policy`], [`current_affinity`]: what the kernel says is in effect.

/// Puts the calling thread back on the normal scheduler (SCHED_OTHER, nice 0) and
/// lets it run on every CPU: for helper threads (log writers, recorders) spawned by a
/// real-time thread, which inherit its FIFO priority and pinning.
pub fn demote_current_thread() -> Result<(), String> {
    // SAFETY: sched_param and cpu_set_t are plain data; SCHED_OTHER needs priority 0.
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        if libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) != 0 {
            return Err(format!(
                "sched_setscheduler: {}",
                std::io::Error::last_os_error()
            ));
        }
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        let cpus = libc::sysconf(libc::_SC_NPROCESSORS_ONLN).max(1) as usize;
        for cpu in 0..cpus.min(8 * std::mem::size_of::<libc::cpu_set_t>()) {
            libc::CPU_SET(cpu, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(format!(
                "sched_setaffinity: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    Ok(())
}

/// Pins the calling thread to `cpu`.
pub fn pin_to_cpu(cpu: usize) -> Result<(), std::io::Error> {
    // SAFETY: cpu_set_t is plain data; CPU_SET checks nothing, so bound `cpu` first.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if cpu >= 8 * std::mem::size_of::<libc::cpu_set_t>() {
            return Err(std::io::Error::from_raw_os_error(libc::EINVAL));
        }
        libc::CPU_SET(cpu, &mut set);
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// The calling thread's scheduling as the kernel reports it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ThreadSched {
    /// `libc::SCHED_*`.
    pub policy: i32,
    /// Real-time priority (0 on the normal scheduler).
    pub priority: i32,
    /// Nice value (meaningful on the normal scheduler).
    pub nice: i32,
}

impl ThreadSched {
    /// "SCHED_FIFO", "SCHED_RR", "SCHED_OTHER", "SCHED_BATCH", "SCHED_IDLE" or "unknown".
    pub fn policy_name(&self) -> &'static str {
        match self.policy {
            libc::SCHED_FIFO => "SCHED_FIFO",
            libc::SCHED_RR => "SCHED_RR",
            libc::SCHED_OTHER => "SCHED_OTHER",
            libc::SCHED_BATCH => "SCHED_BATCH",
            libc::SCHED_IDLE => "SCHED_IDLE",
            _ => "unknown",
        }
    }
}

/// The calling thread's policy, priority and nice value (sched_getscheduler,
/// sched_getparam, getpriority on its own thread id).
pub fn current_sched() -> ThreadSched {
    // SAFETY: queries of the calling thread (tid 0 / gettid) with valid out-pointers.
    unsafe {
        let policy = libc::sched_getscheduler(0);
        let mut param = libc::sched_param { sched_priority: 0 };
        let priority = if libc::sched_getparam(0, &mut param) == 0 {
            param.sched_priority
        } else {
            0
        };
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        let nice = libc::getpriority(libc::PRIO_PROCESS, tid);
        ThreadSched {
            policy,
            priority,
            nice,
        }
    }
}

/// The CPUs the calling thread may run on (sched_getaffinity), ascending.
pub fn current_affinity() -> Result<Vec<usize>, std::io::Error> {
    // SAFETY: cpu_set_t is plain data, filled by the kernel.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok((0..8 * std::mem::size_of::<libc::cpu_set_t>())
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_normal_thread_reads_back_as_sched_other_on_the_cpus_it_was_given() {
        std::thread::spawn(|| {
            demote_current_thread().unwrap();
            let s = current_sched();
            assert_eq!(s.policy_name(), "SCHED_OTHER");
            assert_eq!(s.priority, 0);
            let all = current_affinity().unwrap();
            assert!(!all.is_empty());
            pin_to_cpu(all[0]).unwrap();
            assert_eq!(current_affinity().unwrap(), vec![all[0]]);
        })
        .join()
        .unwrap();
    }
}
