//! Optional real-time settings of the loop thread: mlockall, SCHED_FIFO and
//! CPU affinity. Each one the system refuses is one logged warning; the
//! daemon carries on (architecture.md, reachd).

use crate::config::RealtimeConfig;

/// Applies the options to the calling thread; returns the warnings.
#[must_use]
pub fn apply(config: &RealtimeConfig) -> Vec<String> {
    let mut warnings = Vec::new();
    if config.mlockall {
        let flags = rustix::mm::MlockAllFlags::CURRENT | rustix::mm::MlockAllFlags::FUTURE;
        if let Err(e) = rustix::mm::mlockall(flags) {
            warnings.push(format!(
                "realtime.mlockall refused: {e} (raise LimitMEMLOCK or run with CAP_IPC_LOCK)"
            ));
        }
    }
    if config.fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: config.fifo_priority as i32,
        };
        // SAFETY: sched_setscheduler reads the param struct we own; pid 0 is this thread.
        #[allow(unsafe_code)]
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &raw const param) };
        if rc != 0 {
            warnings.push(format!(
                "realtime.fifo_priority = {} refused: {} (needs CAP_SYS_NICE or an RT limit)",
                config.fifo_priority,
                std::io::Error::last_os_error()
            ));
        }
    }
    if !config.cpu_affinity.is_empty() {
        let mut set = rustix::thread::CpuSet::new();
        for cpu in &config.cpu_affinity {
            set.set(*cpu);
        }
        if let Err(e) = rustix::thread::sched_setaffinity(None, &set) {
            warnings.push(format!(
                "realtime.cpu_affinity {:?} refused: {e}",
                config.cpu_affinity
            ));
        }
    }
    warnings
}

/// Serves every allocation of `threshold` bytes or more with its own
/// mapping, returned to the system when freed (glibc's `M_MMAP_THRESHOLD`;
/// setting it also stops glibc raising the threshold after each large
/// free). For a process that allocates and frees multi-megabyte buffers for
/// ever (reach-rec's MCAP chunks): otherwise they come from the heap and
/// its fragments stay resident. Returns whether the allocator took it.
#[must_use]
pub fn return_large_blocks(threshold: usize) -> bool {
    let Ok(value) = libc::c_int::try_from(threshold) else {
        return false;
    };
    // SAFETY: mallopt only sets an allocator parameter; it touches no memory
    // of ours and is safe to call at any time.
    #[allow(unsafe_code)]
    let rc = unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, value) };
    rc == 1
}
