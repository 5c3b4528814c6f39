//! Real-time scheduling for the threads that feed a device: the host loop on a serial link and
//! the emulated firmware. Granted only where the system allows it (root or `CAP_SYS_NICE`);
//! elsewhere the threads stay ordinary and a loaded machine may delay them past the device's
//! watchdog, which then does its job.

/// The `SCHED_FIFO` priority asked for: above ordinary threads, far below the kernel's own.
pub const PRIORITY: i32 = 10;

/// Put the calling thread under `SCHED_FIFO` at [`PRIORITY`]. Returns whether it was granted.
pub fn raise_priority() -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param {
            sched_priority: PRIORITY,
        };
        // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
        unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
    }
    #[cfg(not(target_os = "linux"))]
    {
        false
    }
}
