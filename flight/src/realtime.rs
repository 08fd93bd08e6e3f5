//! Real-time scheduling of the control thread, where the system permits it.

/// Puts the calling thread in SCHED_FIFO at `priority` (1-99).
///
/// # Errors
/// The OS refused, in words (typically: no RLIMIT_RTPRIO and no CAP_SYS_NICE).
pub fn make_current_thread_fifo(priority: u8) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: pthread_self() is always a valid handle for the calling thread, and `param` is a
    // plain struct that outlives the call.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(format!(
            "SCHED_FIFO {priority}: {} (grant LimitRTPRIO or CAP_SYS_NICE, see deploy/flight.service)",
            std::io::Error::from_raw_os_error(rc)
        ))
    }
}
