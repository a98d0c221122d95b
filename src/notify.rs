//! systemd's notification protocol (sd_notify(3)): datagrams like `READY=1` to the socket named
//! by `$NOTIFY_SOCKET` (a path, or `@name` for the abstract namespace). Without the variable
//! (not run by systemd) every call is a no-op. Sends never block: a full receive queue drops the
//! notification rather than stalling a scan.

use std::os::unix::net::UnixDatagram;
use std::time::Duration;

pub struct Notifier {
    socket: Option<(UnixDatagram, std::os::unix::net::SocketAddr)>,
}

impl Notifier {
    /// From the environment; a malformed or unreachable `$NOTIFY_SOCKET` is logged and ignored.
    pub fn from_env() -> Notifier {
        let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
            return Notifier { socket: None };
        };
        Notifier::to(&path.to_string_lossy())
    }

    /// Notifies the socket at `path` (`@name`: abstract namespace).
    pub fn to(path: &str) -> Notifier {
        let addr = if let Some(name) = path.strip_prefix('@') {
            use std::os::linux::net::SocketAddrExt;
            std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())
        } else {
            std::os::unix::net::SocketAddr::from_pathname(path)
        };
        // Never block the daemon on a busy receiver: a notification that does not fit is dropped.
        let sock = UnixDatagram::unbound().and_then(|s| s.set_nonblocking(true).map(|_| s));
        match (sock, addr) {
            (Ok(s), Ok(a)) => Notifier {
                socket: Some((s, a)),
            },
            (Err(e), _) | (_, Err(e)) => {
                tracing::warn!("NOTIFY_SOCKET {path}: {e}; not notifying systemd");
                Notifier { socket: None }
            }
        }
    }

    pub fn enabled(&self) -> bool {
        self.socket.is_some()
    }

    /// Sends one notification (newline-separated `KEY=value` assignments).
    pub fn notify(&self, msg: &str) {
        if let Some((s, a)) = &self.socket
            && let Err(e) = s.send_to_addr(msg.as_bytes(), a)
        {
            tracing::debug!("sd_notify {msg:?}: {e}");
        }
    }

    /// The watchdog interval systemd expects pings within (`$WATCHDOG_USEC`, for this process).
    pub fn watchdog_interval() -> Option<Duration> {
        let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
        if let Some(pid) = std::env::var("WATCHDOG_PID").ok()
            && pid.parse::<u32>().ok() != Some(std::process::id())
        {
            return None;
        }
        (usec > 0).then(|| Duration::from_micros(usec))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn notifications_reach_a_path_socket() {
        let dir = std::env::temp_dir().join(format!("rollscan-notify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let rx = UnixDatagram::bind(&path).unwrap();
        rx.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let n = Notifier::to(path.to_str().unwrap());
        assert!(n.enabled());
        n.notify("READY=1\nSTATUS=idle");
        let mut buf = [0u8; 64];
        let len = rx.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"READY=1\nSTATUS=idle");
        // A receiver that stops reading must not stall the sender (its queue holds ~10).
        let (tx, done) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for _ in 0..1000 {
                n.notify("WATCHDOG=1");
            }
            let _ = tx.send(());
        });
        assert!(
            done.recv_timeout(Duration::from_secs(20)).is_ok(),
            "notify blocked on a full socket"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
