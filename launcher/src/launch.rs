//! The main job: the bundled SITL as a child process, the onboard process in this one. They
//! share nothing but iceoryx2 services and MAVLink over loopback UDP.

use std::process::{Child, Command, Stdio};

/// A SITL child process, stopped (SIGTERM, then waited for) when dropped.
#[derive(Debug)]
pub struct SitlProcess {
    child: Child,
}

impl SitlProcess {
    /// Starts `<this executable> sitl <args>`.
    ///
    /// # Errors
    /// The OS error when the process cannot start.
    pub fn spawn(args: &[String]) -> std::io::Result<Self> {
        use std::os::unix::process::CommandExt;
        let exe = std::env::current_exe()?;
        let mut cmd = Command::new(exe);
        cmd.arg("sitl").args(args).stdin(Stdio::null());
        // SAFETY: prctl is async-signal-safe; it only asks the kernel to send SIGTERM to the
        // child when this process dies, so a killed flight process never leaves a SITL behind.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let child = cmd.spawn()?;
        Ok(Self { child })
    }

    /// Process id of the child.
    pub fn id(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for SitlProcess {
    fn drop(&mut self) {
        if let Ok(pid) = i32::try_from(self.child.id()) {
            // SAFETY: signalling our own child process.
            unsafe {
                libc::kill(pid, libc::SIGTERM);
            }
        }
        let _ = self.child.wait();
    }
}
