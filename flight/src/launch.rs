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
        let exe = std::env::current_exe()?;
        let child = Command::new(exe)
            .arg("sitl")
            .args(args)
            .stdin(Stdio::null())
            .spawn()?;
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
