//! Transports to the module behind one interface ([`BoxedTransport`]): a serial port (or pty) through
//! `tokio-serial`, and USB HID through `hidapi`. The HID framing (64-byte reports carrying the byte stream) is
//! sans-IO in the protocol crate; the binding here only moves reports.

use std::io::ErrorKind;
use std::path::{Path, PathBuf};
use std::time::Duration;

use compassd_config::HidId;
use thiserror::Error;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::link::BoxedTransport;

/// Where the module is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TransportSpec {
    /// A serial device (or a stable symlink to one, or a pty).
    Serial {
        /// Path.
        path: PathBuf,
        /// Baud rate (ignored by ptys and USB CDC devices).
        baud: u32,
    },
    /// A USB HID device by vendor and product id.
    Hid(HidId),
}

impl std::fmt::Display for TransportSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Serial { path, .. } => write!(f, "{}", path.display()),
            Self::Hid(id) => write!(f, "HID {id}"),
        }
    }
}

impl TransportSpec {
    /// The arguments that make `compassd status` ask this module: `--port PATH` or `--hid VID:PID`.
    pub fn status_args(&self) -> String {
        match self {
            Self::Serial { path, .. } => format!("--port {}", path.display()),
            Self::Hid(id) => format!("--hid {id}"),
        }
    }
}

impl From<compassd_config::Transport> for TransportSpec {
    fn from(t: compassd_config::Transport) -> Self {
        match t {
            compassd_config::Transport::Serial { path, baud } => Self::Serial { path, baud },
            compassd_config::Transport::Hid(id) => Self::Hid(id),
        }
    }
}

/// The device a [`TransportError`] is about.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Device {
    /// A serial device (or pty) by path.
    Serial(PathBuf),
    /// A USB HID device by id.
    Hid(HidId),
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Serial(path) => write!(f, "{}", path.display()),
            Self::Hid(id) => write!(f, "HID {id}"),
        }
    }
}

/// Why a transport could not be opened; each says what to do.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TransportError {
    /// Nothing at that path.
    #[error(
        "{0}: no such device: is the module plugged in? (`compassd devices` lists what is there)"
    )]
    NotFound(PathBuf),
    /// Permission denied.
    #[error("{0}: permission denied: add the user to the `dialout` group (then log in again), or install dist/99-compassd.rules")]
    PermissionDenied(PathBuf),
    /// Another program has the port.
    #[error("{0}: the port is busy: another program (ModemManager, a terminal, another compassd) has it open; stop it and try again")]
    Busy(PathBuf),
    /// Any other failure.
    #[error("{device}: cannot open: {why}")]
    Other {
        /// The device.
        device: Device,
        /// Why, in the serial or HID library's words.
        why: String,
    },
    /// No HID device with that id.
    #[error("no USB HID device {0} found: is the module plugged in? (`compassd devices` lists HID devices)")]
    HidNotFound(HidId),
}

/// The OS error of a busy device ("Device or resource busy", 16 on Linux).
const EBUSY: i32 = libc::EBUSY;

fn classify(
    path: &Path,
    kind: Option<ErrorKind>,
    raw_os: Option<i32>,
    text: String,
) -> TransportError {
    match (kind, raw_os) {
        (Some(ErrorKind::NotFound), _) | (_, Some(libc::ENOENT)) | (_, Some(libc::ENODEV)) => {
            TransportError::NotFound(path.to_owned())
        }
        (Some(ErrorKind::PermissionDenied), _) | (_, Some(libc::EACCES)) => {
            TransportError::PermissionDenied(path.to_owned())
        }
        (Some(ErrorKind::ResourceBusy), _) | (_, Some(EBUSY)) => {
            TransportError::Busy(path.to_owned())
        }
        // Last fallback, only when nothing typed came: serialport's `ErrorKind::Unknown` keeps the errno of an
        // error it does not map only in its description (`Device or resource busy` for EBUSY).
        (None, None) if text.contains("busy") || text.contains("Busy") => {
            TransportError::Busy(path.to_owned())
        }
        _ => TransportError::Other {
            device: Device::Serial(path.to_owned()),
            why: text,
        },
    }
}

/// Opens a serial device in raw mode, exclusively.
pub fn open_serial(path: &Path, baud: u32) -> Result<BoxedTransport, TransportError> {
    // Check the path first: tokio-serial's error for a missing node is less specific.
    if let Err(e) = std::fs::metadata(path) {
        return Err(classify(
            path,
            Some(e.kind()),
            e.raw_os_error(),
            e.to_string(),
        ));
    }
    let builder =
        tokio_serial::new(path.to_string_lossy(), baud).timeout(Duration::from_millis(100));
    match tokio_serial::SerialStream::open(&builder) {
        Ok(mut port) => {
            // TIOCEXCL: a second opener gets EBUSY instead of interleaved reads.
            if let Err(e) = port.set_exclusive(true) {
                tracing::debug!(error = %e, "could not make the port exclusive");
            }
            Ok(Box::new(port))
        }
        Err(e) => {
            let kind = match e.kind {
                // The node exists (checked above), so "no device" here is the exclusive lock refusing us:
                // another program has the port.
                tokio_serial::ErrorKind::NoDevice => {
                    return Err(TransportError::Busy(path.to_owned()))
                }
                tokio_serial::ErrorKind::Io(k) => Some(k),
                _ => None,
            };
            Err(classify(path, kind, None, e.description))
        }
    }
}

/// Opens the transport.
pub fn open(spec: &TransportSpec) -> Result<BoxedTransport, TransportError> {
    match spec {
        TransportSpec::Serial { path, baud } => open_serial(path, *baud),
        TransportSpec::Hid(id) => open_hid(*id),
    }
}

/// Opens a HID module and bridges its reports to a byte stream: a thread owns the device (hidapi is
/// blocking), a task moves bytes between it and the duplex end the link uses.
pub fn open_hid(id: HidId) -> Result<BoxedTransport, TransportError> {
    let api = hidapi::HidApi::new().map_err(|e| TransportError::Other {
        device: Device::Hid(id),
        why: e.to_string(),
    })?;
    let device = api
        .open(id.vendor_id, id.product_id)
        .map_err(|_| TransportError::HidNotFound(id))?;
    let (host_end, mut bridge_end) = tokio::io::duplex(64 * 1024);
    let (to_dev_tx, to_dev_rx) = std::sync::mpsc::channel::<Vec<u8>>();
    let (from_dev_tx, mut from_dev_rx) = tokio::sync::mpsc::channel::<Vec<u8>>(256);
    std::thread::spawn(move || {
        let mut report = [0u8; compassd_protocol::HID_REPORT_LEN];
        loop {
            while let Ok(bytes) = to_dev_rx.try_recv() {
                for r in
                    compassd_protocol::hid_reports(compassd_protocol::HID_REPORT_ID_OUT, &bytes)
                {
                    if device.write(&r).is_err() {
                        return;
                    }
                }
            }
            match device.read_timeout(&mut report, 20) {
                Ok(0) => {}
                Ok(n) => {
                    let got = report
                        .get(..n)
                        .and_then(compassd_protocol::hid_report_stream_bytes);
                    if let Some(bytes) = got {
                        if from_dev_tx.blocking_send(bytes.to_vec()).is_err() {
                            return;
                        }
                    }
                }
                Err(_) => return,
            }
        }
    });
    tokio::spawn(async move {
        let mut buf = [0u8; 1024];
        loop {
            tokio::select! {
                r = bridge_end.read(&mut buf) => match r {
                    Ok(0) | Err(_) => return,
                    Ok(n) => if to_dev_tx.send(buf.get(..n).unwrap_or_default().to_vec()).is_err() { return },
                },
                incoming = from_dev_rx.recv() => match incoming {
                    Some(bytes) => if bridge_end.write_all(&bytes).await.is_err() { return },
                    // The device thread ended (unplugged): closing the duplex ends the link's stream.
                    None => return,
                },
            }
        }
    });
    Ok(Box::new(host_end))
}

/// A device found by `compassd devices`.
#[derive(Debug, Clone, PartialEq)]
pub struct FoundDevice {
    /// How to reach it.
    pub spec: TransportSpec,
    /// What the system says it is.
    pub description: String,
    /// Its USB vendor and product id, when it is a USB device.
    pub usb_id: Option<HidId>,
    /// Its device-info answer, when it answered: model, serial, firmware.
    pub answer: Option<String>,
}

/// Lists serial ports and HID devices, asking each for its device info.
pub async fn list_devices(timeout: Duration) -> Vec<FoundDevice> {
    let mut found = enumerate_devices();
    for f in &mut found {
        f.answer = probe(&f.spec, timeout).await;
    }
    found
}

/// Lists serial ports and HID devices as the system describes them, without opening any (nothing is written
/// to a port, its line settings are left alone).
pub fn enumerate_devices() -> Vec<FoundDevice> {
    let mut found = Vec::new();
    if let Ok(ports) = tokio_serial::available_ports() {
        for p in ports {
            let description = match &p.port_type {
                tokio_serial::SerialPortType::UsbPort(u) => format!(
                    "USB {:04x}:{:04x} serial {} {}",
                    u.vid,
                    u.pid,
                    u.serial_number.as_deref().unwrap_or("?"),
                    u.product.as_deref().unwrap_or("")
                ),
                other => format!("{other:?}"),
            };
            let usb_id = match &p.port_type {
                tokio_serial::SerialPortType::UsbPort(u) => Some(HidId {
                    vendor_id: u.vid,
                    product_id: u.pid,
                }),
                _ => None,
            };
            found.push(FoundDevice {
                usb_id,
                spec: TransportSpec::Serial {
                    path: PathBuf::from(&p.port_name),
                    baud: 115_200,
                },
                description,
                answer: None,
            });
        }
    }
    if let Ok(api) = hidapi::HidApi::new() {
        for d in api.device_list() {
            found.push(FoundDevice {
                spec: TransportSpec::Hid(HidId {
                    vendor_id: d.vendor_id(),
                    product_id: d.product_id(),
                }),
                description: format!(
                    "USB HID {:04x}:{:04x} serial {} {}",
                    d.vendor_id(),
                    d.product_id(),
                    d.serial_number().unwrap_or("?"),
                    d.product_string().unwrap_or("")
                ),
                usb_id: Some(HidId {
                    vendor_id: d.vendor_id(),
                    product_id: d.product_id(),
                }),
                answer: None,
            });
        }
    }
    found
}

/// Asks a device for its info; `Some(description)` when it answers like a compass module.
pub async fn probe(spec: &TransportSpec, timeout: Duration) -> Option<String> {
    let io = open(spec).ok()?;
    let (mut link, _events) = crate::link::DeviceLink::new(io, timeout);
    let info = match link.device_info().await {
        Ok(info) => info,
        Err(crate::link::LinkError::ForeignVersion { version, .. }) => {
            return Some(format!(
                "answers in protocol {version}, NOT COMPATIBLE: upgrade compassd"
            ))
        }
        Err(_) => return None,
    };
    // The compatibility check of every opener (docs/protocol.md 4.4): an incompatible module is listed, and
    // says why, but nothing else is sent to it.
    let compat = match info.check_compatible() {
        Ok(()) => String::new(),
        Err(why) => format!(", NOT COMPATIBLE: {why}"),
    };
    Some(format!(
        "{} serial {} firmware {}.{}.{}, protocol {}{compat}",
        info.model_str().unwrap_or("?"),
        info.serial,
        info.firmware.major,
        info.firmware.minor,
        info.firmware.patch,
        info.protocol_version
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A busy port is told by the typed error (the errno or the kind); the text only when nothing typed came.
    #[test]
    fn busy_is_told_by_the_typed_error() {
        let p = Path::new("/dev/ttyACM0");
        let busy = TransportError::Busy(p.to_owned());
        assert_eq!(classify(p, None, Some(EBUSY), String::new()), busy);
        assert_eq!(
            classify(p, Some(ErrorKind::ResourceBusy), None, String::new()),
            busy
        );
        assert_eq!(
            classify(p, None, None, "Device or resource busy".into()),
            busy
        );
        assert!(matches!(
            classify(p, Some(ErrorKind::InvalidInput), None, "busy".into()),
            TransportError::Other { .. }
        ));
    }
}
