//! systemd service notifications (`sd_notify(3)`), hand-written over a Unix datagram socket.
//!
//! Every function is a no-op returning `Ok(false)` when `$NOTIFY_SOCKET` is unset (not run by
//! systemd with `Type=notify`). `$NOTIFY_SOCKET` is an absolute path or, starting with `@`,
//! a Linux abstract socket name. The `*_to` functions take the socket explicitly (tests).

use std::ffi::OsStr;
use std::io;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

/// One notification state; several can go in one datagram (one per line).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum NotifyState<'a> {
    /// `READY=1`: start-up finished (device open, outputs bound).
    Ready,
    /// `STATUS=...`: free-form status text shown by `systemctl status` (newlines become spaces).
    Status(&'a str),
    /// `WATCHDOG=1`: watchdog keep-alive ping.
    Watchdog,
    /// `STOPPING=1`: shutdown started.
    Stopping,
    /// `RELOADING=1` with `MONOTONIC_USEC=` (required by `Type=notify-reload`): reload started;
    /// send `Ready` when done.
    Reloading,
}

/// The datagram payload for `states`, one `KEY=VALUE` per line.
pub(crate) fn notify_message(states: &[NotifyState<'_>]) -> String {
    let mut lines = Vec::with_capacity(states.len());
    for state in states {
        match state {
            NotifyState::Ready => lines.push("READY=1".to_owned()),
            NotifyState::Status(text) => {
                lines.push(format!("STATUS={}", text.replace(['\n', '\r'], " ")))
            }
            NotifyState::Watchdog => lines.push("WATCHDOG=1".to_owned()),
            NotifyState::Stopping => lines.push("STOPPING=1".to_owned()),
            NotifyState::Reloading => {
                lines.push("RELOADING=1".to_owned());
                lines.push(format!("MONOTONIC_USEC={}", monotonic_usec()));
            }
        }
    }
    let mut msg = lines.join("\n");
    msg.push('\n');
    msg
}

/// `CLOCK_MONOTONIC` in microseconds (what systemd compares `MONOTONIC_USEC=` against).
fn monotonic_usec() -> u128 {
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    let secs = u128::try_from(ts.tv_sec).unwrap_or(0);
    let nanos = u128::try_from(ts.tv_nsec).unwrap_or(0);
    secs * 1_000_000 + nanos / 1_000
}

/// The socket address named by a `$NOTIFY_SOCKET` value.
fn notify_addr(socket: &OsStr) -> io::Result<SocketAddr> {
    let bytes = socket.as_bytes();
    match bytes.first() {
        Some(b'/') => SocketAddr::from_pathname(socket),
        Some(b'@') => abstract_addr(&bytes[1..]),
        _ => Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("unsupported NOTIFY_SOCKET {socket:?} (need an absolute path or @abstract)"),
        )),
    }
}

#[cfg(any(target_os = "linux", target_os = "android"))]
fn abstract_addr(name: &[u8]) -> io::Result<SocketAddr> {
    #[cfg(target_os = "android")]
    use std::os::android::net::SocketAddrExt as _;
    #[cfg(target_os = "linux")]
    use std::os::linux::net::SocketAddrExt as _;
    SocketAddr::from_abstract_name(name)
}

#[cfg(not(any(target_os = "linux", target_os = "android")))]
fn abstract_addr(_name: &[u8]) -> io::Result<SocketAddr> {
    Err(io::Error::new(
        io::ErrorKind::Unsupported,
        "abstract Unix sockets need Linux",
    ))
}

/// Send `states` to the notification socket `socket` (a `$NOTIFY_SOCKET` value).
pub(crate) fn notify_to(socket: &OsStr, states: &[NotifyState<'_>]) -> io::Result<()> {
    let addr = notify_addr(socket)?;
    let sock = UnixDatagram::unbound()?;
    let msg = notify_message(states);
    let sent = sock.send_to_addr(msg.as_bytes(), &addr)?;
    if sent == msg.len() {
        Ok(())
    } else {
        Err(io::Error::new(
            io::ErrorKind::WriteZero,
            "short sd_notify datagram",
        ))
    }
}

/// Send `states` to `$NOTIFY_SOCKET`; `Ok(false)` when it is unset or empty.
pub(crate) fn notify(states: &[NotifyState<'_>]) -> io::Result<bool> {
    match std::env::var_os("NOTIFY_SOCKET") {
        Some(socket) if !socket.is_empty() => notify_to(&socket, states).map(|()| true),
        _ => Ok(false),
    }
}

/// `READY=1`.
pub(crate) fn ready() -> io::Result<bool> {
    notify(&[NotifyState::Ready])
}

/// `STATUS=<text>`.
pub(crate) fn status(text: &str) -> io::Result<bool> {
    notify(&[NotifyState::Status(text)])
}

/// `WATCHDOG=1`.
pub(crate) fn watchdog() -> io::Result<bool> {
    notify(&[NotifyState::Watchdog])
}

/// `STOPPING=1`.
pub(crate) fn stopping() -> io::Result<bool> {
    notify(&[NotifyState::Stopping])
}

/// `RELOADING=1` (with `MONOTONIC_USEC=`).
pub(crate) fn reloading() -> io::Result<bool> {
    notify(&[NotifyState::Reloading])
}

/// How often to send `WATCHDOG=1`: half of `$WATCHDOG_USEC`, or `None` when the watchdog is
/// off or meant for another process (`$WATCHDOG_PID` set and not ours).
pub(crate) fn watchdog_interval() -> Option<Duration> {
    let usec = std::env::var("WATCHDOG_USEC").ok();
    let pid = std::env::var("WATCHDOG_PID").ok();
    watchdog_interval_from(usec.as_deref(), pid.as_deref(), std::process::id())
}

/// [`watchdog_interval`] on explicit values of `$WATCHDOG_USEC`, `$WATCHDOG_PID` and our pid.
pub(crate) fn watchdog_interval_from(
    watchdog_usec: Option<&str>,
    watchdog_pid: Option<&str>,
    own_pid: u32,
) -> Option<Duration> {
    if let Some(pid) = watchdog_pid {
        if pid.trim().parse::<u32>().ok()? != own_pid {
            return None;
        }
    }
    let usec: u64 = watchdog_usec?.trim().parse().ok()?;
    if usec == 0 {
        return None;
    }
    Some(Duration::from_micros(usec / 2))
}

#[cfg(test)]
mod tests {
    use std::os::unix::ffi::OsStrExt as _;

    use super::*;

    fn recv(sock: &UnixDatagram) -> String {
        let mut buf = [0u8; 4096];
        let n = sock.recv(&mut buf).expect("datagram");
        String::from_utf8(buf[..n].to_vec()).expect("utf-8")
    }

    #[test]
    fn messages_reach_a_path_socket() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("notify.sock");
        let sock = UnixDatagram::bind(&path).expect("bind");
        sock.set_read_timeout(Some(Duration::from_secs(10)))
            .expect("timeout");
        let target = path.as_os_str();

        notify_to(target, &[NotifyState::Ready]).expect("send");
        assert_eq!(recv(&sock), "READY=1\n");
        notify_to(target, &[NotifyState::Status("calibrating\nstep 2")]).expect("send");
        assert_eq!(recv(&sock), "STATUS=calibrating step 2\n");
        notify_to(target, &[NotifyState::Watchdog]).expect("send");
        assert_eq!(recv(&sock), "WATCHDOG=1\n");
        notify_to(target, &[NotifyState::Stopping]).expect("send");
        assert_eq!(recv(&sock), "STOPPING=1\n");
        notify_to(target, &[NotifyState::Reloading]).expect("send");
        let msg = recv(&sock);
        let mut lines = msg.lines();
        assert_eq!(lines.next(), Some("RELOADING=1"));
        let usec: u128 = lines
            .next()
            .and_then(|l| l.strip_prefix("MONOTONIC_USEC="))
            .and_then(|v| v.parse().ok())
            .expect("MONOTONIC_USEC");
        assert!(usec > 0);
        notify_to(
            target,
            &[NotifyState::Ready, NotifyState::Status("running")],
        )
        .expect("send");
        assert_eq!(recv(&sock), "READY=1\nSTATUS=running\n");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn messages_reach_an_abstract_socket() {
        use std::os::linux::net::SocketAddrExt as _;
        let name = format!("compassd-test-notify-{}", std::process::id());
        let addr = SocketAddr::from_abstract_name(name.as_bytes()).expect("addr");
        let sock = UnixDatagram::bind_addr(&addr).expect("bind");
        sock.set_read_timeout(Some(Duration::from_secs(10)))
            .expect("timeout");
        let target = format!("@{name}");
        notify_to(
            OsStr::from_bytes(target.as_bytes()),
            &[NotifyState::Watchdog],
        )
        .expect("send");
        assert_eq!(recv(&sock), "WATCHDOG=1\n");
    }

    #[test]
    fn bad_socket_values_are_errors() {
        assert!(notify_to(OsStr::new("relative/path"), &[NotifyState::Ready]).is_err());
        assert!(notify_to(OsStr::new("vsock:2:1234"), &[NotifyState::Ready]).is_err());
        let dir = tempfile::tempdir().expect("tempdir");
        let missing = dir.path().join("nobody-listens");
        assert!(notify_to(missing.as_os_str(), &[NotifyState::Ready]).is_err());
    }

    #[test]
    fn watchdog_interval_is_half_and_checks_pid() {
        let half = Some(Duration::from_secs(5));
        assert_eq!(watchdog_interval_from(Some("10000000"), None, 42), half);
        assert_eq!(
            watchdog_interval_from(Some("10000000"), Some("42"), 42),
            half
        );
        assert_eq!(
            watchdog_interval_from(Some("10000000"), Some("41"), 42),
            None
        );
        assert_eq!(
            watchdog_interval_from(Some("10000000"), Some("x"), 42),
            None
        );
        assert_eq!(watchdog_interval_from(Some("0"), None, 42), None);
        assert_eq!(watchdog_interval_from(Some("soon"), None, 42), None);
        assert_eq!(watchdog_interval_from(None, Some("42"), 42), None);
    }
}
