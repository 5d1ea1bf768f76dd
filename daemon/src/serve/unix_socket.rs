//! The JSON-lines Unix socket file: created with mode 0660, stale files replaced, removed on shutdown.

use std::fs;
use std::io;
use std::os::unix::fs::{FileTypeExt as _, MetadataExt as _, PermissionsExt as _};
use std::path::{Path, PathBuf};

use super::ServeError;

/// Mode of the socket file: owner and group may connect.
pub(super) const SOCKET_MODE: u32 = 0o660;

/// A bound Unix listener and the identity of its socket file.
pub(super) struct BoundUnix {
    pub(super) listener: tokio::net::UnixListener,
    pub(super) path: PathBuf,
    dev: u64,
    ino: u64,
}

/// Bind `path` as a listening socket with mode 0660.
///
/// An existing socket file nobody listens on (left by a crash) is replaced; a socket with a
/// live server, or a file that is not a socket, is an error. The socket is bound under a
/// temporary name in the same directory, given its mode, then renamed over `path`, so it is
/// never reachable at `path` with the wrong mode.
pub(super) fn bind(key: &'static str, path: &Path) -> Result<BoundUnix, ServeError> {
    let err = |source: io::Error| ServeError::Unix {
        key,
        path: path.to_owned(),
        source,
    };
    match fs::symlink_metadata(path) {
        Ok(meta) if !meta.file_type().is_socket() => {
            return Err(ServeError::NotASocket {
                key,
                path: path.to_owned(),
            })
        }
        Ok(_) => match std::os::unix::net::UnixStream::connect(path) {
            Ok(_) => {
                return Err(ServeError::UnixInUse {
                    key,
                    path: path.to_owned(),
                })
            }
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {
                tracing::info!(path = %path.display(), "replacing stale Unix socket");
            }
            Err(e) => return Err(err(e)),
        },
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(err(e)),
    }

    let file_name = path
        .file_name()
        .ok_or_else(|| err(io::Error::new(io::ErrorKind::InvalidInput, "no file name")))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(file_name);
    tmp_name.push(format!(".{}.tmp", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    match fs::remove_file(&tmp) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(err(e)),
    }

    let listener = std::os::unix::net::UnixListener::bind(&tmp).map_err(err)?;
    let placed = fs::set_permissions(&tmp, fs::Permissions::from_mode(SOCKET_MODE))
        .and_then(|()| fs::rename(&tmp, path));
    if let Err(e) = placed {
        let _ = fs::remove_file(&tmp);
        return Err(err(e));
    }
    let meta = fs::symlink_metadata(path).map_err(err)?;
    listener.set_nonblocking(true).map_err(err)?;
    let listener = tokio::net::UnixListener::from_std(listener).map_err(err)?;
    Ok(BoundUnix {
        listener,
        path: path.to_owned(),
        dev: meta.dev(),
        ino: meta.ino(),
    })
}

impl BoundUnix {
    /// Split into the listener and a guard that removes the socket file.
    pub(super) fn into_parts(self) -> (tokio::net::UnixListener, SocketFile) {
        (
            self.listener,
            SocketFile {
                path: self.path,
                dev: self.dev,
                ino: self.ino,
            },
        )
    }
}

/// Removes the socket file when dropped, unless the path was meanwhile replaced by another file.
pub(super) struct SocketFile {
    path: PathBuf,
    dev: u64,
    ino: u64,
}

impl Drop for SocketFile {
    fn drop(&mut self) {
        let ours = fs::symlink_metadata(&self.path)
            .map(|m| m.dev() == self.dev && m.ino() == self.ino)
            .unwrap_or(false);
        if ours {
            match fs::remove_file(&self.path) {
                Ok(()) => tracing::debug!(path = %self.path.display(), "removed Unix socket"),
                Err(e) => {
                    tracing::warn!(path = %self.path.display(), error = %e, "cannot remove Unix socket")
                }
            }
        }
    }
}
