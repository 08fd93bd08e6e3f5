//! The relay's Zenoh session: peer mode, the endpoints it is told and no others, and the
//! user/password authentication of a key file.

use crate::RelayError;
use std::path::Path;

/// How the session reaches the other end.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LinkConfig {
    /// Endpoints to listen on (`tcp/10.77.0.1:7447`).
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// The shared key: user and password, the same on both ends.
    pub key: Option<Key>,
}

/// User and password of the link's authentication.
#[derive(Clone, PartialEq, Eq)]
pub struct Key {
    /// User name.
    pub user: String,
    /// Password.
    pub password: String,
    /// The file they came from (Zenoh reads the accepted users from it).
    pub path: String,
}

impl std::fmt::Debug for Key {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the password, in a log or an error.
        f.debug_struct("Key")
            .field("user", &self.user)
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

impl Key {
    /// Reads a key file: one line `user:password` (Zenoh's dictionary format), readable by
    /// its owner only.
    ///
    /// # Errors
    /// [`RelayError::KeyFile`] when it cannot be read, is open to others, or is not one such
    /// line.
    pub fn from_file(path: &Path) -> Result<Self, RelayError> {
        let err = |reason: String| RelayError::KeyFile {
            path: path.display().to_string(),
            reason,
        };
        let meta = std::fs::metadata(path).map_err(|e| err(e.to_string()))?;
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = meta.permissions().mode() & 0o777;
            if mode & 0o077 != 0 {
                return Err(err(format!(
                    "mode {mode:o}: others can read it (chmod 600 it)"
                )));
            }
        }
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let lines: Vec<&str> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect();
        let [line] = lines.as_slice() else {
            return Err(err(format!(
                "{} lines: expected one `user:password`",
                lines.len()
            )));
        };
        let Some((user, password)) = line.split_once(':') else {
            return Err(err("expected `user:password`".into()));
        };
        if user.is_empty() || password.len() < 16 {
            return Err(err(
                "an empty user, or a password shorter than 16 characters".into(),
            ));
        }
        Ok(Self {
            user: user.into(),
            password: password.into(),
            path: path.display().to_string(),
        })
    }
}

/// Checks that `e` is a TCP endpoint (`tcp/ADDRESS:PORT`), the one transport built in.
fn tcp_endpoint(e: &str) -> Result<String, RelayError> {
    let rest = e
        .strip_prefix("tcp/")
        .ok_or_else(|| RelayError::Endpoint(e.into()))?;
    rest.parse::<std::net::SocketAddr>()
        .map_err(|_| RelayError::Endpoint(e.into()))?;
    Ok(e.into())
}

impl LinkConfig {
    /// The Zenoh configuration of this link.
    ///
    /// # Errors
    /// [`RelayError::Endpoint`] for an endpoint that is not `tcp/ADDRESS:PORT`,
    /// [`RelayError::Zenoh`] when Zenoh refuses a setting.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, RelayError> {
        let listen = self
            .listen
            .iter()
            .map(|e| tcp_endpoint(e))
            .collect::<Result<Vec<_>, _>>()?;
        let connect = self
            .connect
            .iter()
            .map(|e| tcp_endpoint(e))
            .collect::<Result<Vec<_>, _>>()?;
        let json = |v: &Vec<String>| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
        let mut c = zenoh::Config::default();
        let z = |e: zenoh::Error| RelayError::Zenoh(e.to_string());
        c.insert_json5("mode", "\"peer\"").map_err(z)?;
        // Only the endpoints named: Zenoh's default scouting sends multicast to the LAN.
        c.insert_json5("scouting/multicast/enabled", "false")
            .map_err(z)?;
        c.insert_json5("scouting/gossip/enabled", "false")
            .map_err(z)?;
        c.insert_json5("listen/endpoints", &json(&listen))
            .map_err(z)?;
        c.insert_json5("connect/endpoints", &json(&connect))
            .map_err(z)?;
        // The connecting side retries until the listening side is up (either may start first).
        c.insert_json5("connect/timeout_ms", "-1").map_err(z)?;
        c.insert_json5("connect/exit_on_failure", "false")
            .map_err(z)?;
        if let Some(k) = &self.key {
            let s = |v: &str| serde_json::to_string(v).unwrap_or_default();
            c.insert_json5("transport/auth/usrpwd/user", &s(&k.user))
                .map_err(z)?;
            c.insert_json5("transport/auth/usrpwd/password", &s(&k.password))
                .map_err(z)?;
            c.insert_json5("transport/auth/usrpwd/dictionary_file", &s(&k.path))
                .map_err(z)?;
        }
        Ok(c)
    }

    /// Opens the session.
    ///
    /// # Errors
    /// As [`Self::zenoh_config`], and [`RelayError::Zenoh`] when the session does not open.
    pub fn open(&self) -> Result<zenoh::Session, RelayError> {
        use zenoh::Wait;
        zenoh::open(self.zenoh_config()?)
            .wait()
            .map_err(|e| RelayError::Zenoh(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key_file(text: &str, mode: u32) -> tempfile_path::TempPath {
        tempfile_path::write(text, mode)
    }

    /// A file under the target directory that goes when dropped.
    mod tempfile_path {
        pub struct TempPath(pub std::path::PathBuf);
        impl Drop for TempPath {
            fn drop(&mut self) {
                let _ = std::fs::remove_file(&self.0);
            }
        }
        pub fn write(text: &str, mode: u32) -> TempPath {
            use std::os::unix::fs::PermissionsExt;
            static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
            let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let p = std::env::temp_dir().join(format!("relay_key_{}_{n}", std::process::id()));
            std::fs::write(&p, text).expect("write");
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).expect("chmod");
            TempPath(p)
        }
    }

    #[test]
    fn a_key_file_is_one_private_line_of_user_and_password() {
        let good = key_file("bench:0123456789abcdef0123\n", 0o600);
        let k = Key::from_file(&good.0).expect("good key");
        assert_eq!(k.user, "bench");
        assert!(
            !format!("{k:?}").contains("0123456789"),
            "no password in Debug"
        );
        for (text, mode, why) in [
            ("bench:0123456789abcdef0123\n", 0o644, "others can read it"),
            ("bench0123456789abcdef0123\n", 0o600, "user:password"),
            ("bench:short\n", 0o600, "shorter than 16"),
            ("a:0123456789abcdef\nb:0123456789abcdef\n", 0o600, "2 lines"),
            ("", 0o600, "0 lines"),
        ] {
            let f = key_file(text, mode);
            let e = Key::from_file(&f.0).expect_err(why).to_string();
            assert!(e.contains(why), "{e}");
        }
        assert!(Key::from_file(Path::new("/nonexistent/key")).is_err());
    }

    #[test]
    fn only_tcp_endpoints_with_an_address_are_taken() {
        let ok = LinkConfig {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec!["tcp/[::1]:7448".into()],
            key: None,
        };
        assert!(ok.zenoh_config().is_ok());
        for bad in [
            "udp/127.0.0.1:7447",
            "tcp/localhost",
            "127.0.0.1:7447",
            "tcp/",
        ] {
            let c = LinkConfig {
                connect: vec![bad.into()],
                ..LinkConfig::default()
            };
            assert!(
                matches!(c.zenoh_config(), Err(RelayError::Endpoint(_))),
                "{bad}"
            );
        }
    }
}
