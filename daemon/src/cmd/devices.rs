//! `compassd devices`: what is plugged in.
//!
//! Listing writes nothing: a GPS or AIS receiver on `/dev/ttyS0` must not get a probe frame, nor have its
//! line settings touched. Only ports that can be the module are asked for their device info: those with the
//! module's USB ids (the pid.codes id the firmware ships with, or `device.hid`), and the port that the
//! configured `device.port` (the udev symlink, `/dev/compass0` by default) is or points to. `--probe` asks
//! every port.

use std::path::PathBuf;
use std::time::Duration;

use compassd_config::{HidId, Settings, Transport};
use compassd_host::transport::{self, FoundDevice, TransportSpec};

/// The module's own USB id (pid.codes), as its firmware enumerates.
pub(crate) const MODULE_USB_ID: HidId = HidId {
    vendor_id: 0x1209,
    product_id: 0xC0DE,
};

/// Options of `compassd devices`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DevicesOptions {
    /// Ask every port, not only those that can be the module.
    pub probe_all: bool,
    /// The settings (their transport, from `device.port` or `device.hid`, says where the module is).
    pub settings: Settings,
}

/// Why a device is asked, or `None` when it is only listed.
fn probe_reason(
    f: &FoundDevice,
    configured: &Transport,
    symlink: Option<&(PathBuf, PathBuf)>,
) -> Option<String> {
    if let Some(id) = f.usb_id {
        if id == MODULE_USB_ID {
            return Some(format!("the module's USB id {id}"));
        }
        if *configured == Transport::Hid(id) {
            return Some(format!("device.hid {id}"));
        }
    }
    let TransportSpec::Serial { path, .. } = &f.spec else {
        return None;
    };
    let (link, target) = symlink?;
    (path == target || path == link).then(|| format!("{} points to it", link.display()))
}

/// The configured serial port (`device.port`, else `/dev/compass0`) and what it resolves to.
fn configured_port(configured: &Transport) -> Option<(PathBuf, PathBuf)> {
    let Transport::Serial { path: link, .. } = configured else {
        return None;
    };
    let target = std::fs::canonicalize(link).ok()?;
    Some((link.clone(), target))
}

/// `compassd devices`: serial ports and HID devices; those that can be the module are asked who they are.
pub(crate) async fn list_devices(opts: DevicesOptions) -> anyhow::Result<()> {
    let mut found = transport::enumerate_devices();
    let symlink = configured_port(&opts.settings.device.transport);
    // The configured port may be a pty or a device the system does not enumerate (the simulator's link).
    if let Some((link, target)) = &symlink {
        let listed = found.iter().any(|f| {
            matches!(&f.spec, TransportSpec::Serial { path, .. } if path == target || path == link)
        });
        if !listed {
            found.push(FoundDevice {
                spec: TransportSpec::Serial {
                    path: target.clone(),
                    baud: opts.settings.device.baud,
                },
                description: format!("(configured as {})", link.display()),
                usb_id: None,
                answer: None,
            });
        }
    }
    let mut out = String::new();
    if found.is_empty() {
        out.push_str("no serial ports or HID devices found\n");
    }
    for f in &mut found {
        let reason = probe_reason(f, &opts.settings.device.transport, symlink.as_ref());
        let note = match (&reason, opts.probe_all) {
            (Some(_), _) | (None, true) => {
                f.answer = transport::probe(&f.spec, Duration::from_millis(300)).await;
                match (&f.answer, &reason) {
                    (Some(a), _) => format!("  [{a}]"),
                    (None, Some(why)) => format!("  (asked, as {why}: no answer)"),
                    (None, None) => "  (asked: no answer)".to_owned(),
                }
            }
            (None, false) => "  (not asked)".to_owned(),
        };
        let mark = if f.answer.is_some() { "*" } else { " " };
        out.push_str(&format!(
            "{mark} {:<24} {}{note}\n",
            f.spec.to_string(),
            f.description
        ));
    }
    out.push_str(
        "(* = answered the device-info request. Only ports with the module's USB id or the configured \
         device.port were asked; `compassd devices --probe` asks every port, writing a request to each.)\n",
    );
    print_quietly(&out);
    Ok(())
}

/// Prints to stdout; a closed stdout (`compassd devices | head -1`) is not an error worth a panic.
pub(crate) fn print_quietly(text: &str) {
    use std::io::Write as _;
    let mut stdout = std::io::stdout().lock();
    let _ = stdout.write_all(text.as_bytes());
    let _ = stdout.flush();
}

#[cfg(test)]
mod tests {
    use super::*;

    fn serial(path: &str, usb: Option<HidId>) -> FoundDevice {
        FoundDevice {
            spec: TransportSpec::Serial {
                path: PathBuf::from(path),
                baud: 115_200,
            },
            description: String::new(),
            usb_id: usb,
            answer: None,
        }
    }

    #[test]
    fn only_ports_that_can_be_the_module_are_asked() {
        let config = Settings::default().device.transport;
        let link = (
            PathBuf::from("/dev/compass0"),
            PathBuf::from("/dev/ttyUSB1"),
        );
        let gps = serial("/dev/ttyS0", None);
        assert_eq!(probe_reason(&gps, &config, Some(&link)), None);
        let ftdi = serial(
            "/dev/ttyUSB0",
            Some(HidId {
                vendor_id: 0x0403,
                product_id: 0x6015,
            }),
        );
        assert_eq!(probe_reason(&ftdi, &config, Some(&link)), None);
        let module = serial("/dev/ttyACM0", Some(MODULE_USB_ID));
        assert!(probe_reason(&module, &config, None).is_some());
        let via_link = serial("/dev/ttyUSB1", None);
        assert_eq!(
            probe_reason(&via_link, &config, Some(&link)).as_deref(),
            Some("/dev/compass0 points to it")
        );
        let id = HidId {
            vendor_id: 0x0403,
            product_id: 0x6015,
        };
        let hid_config = Transport::Hid(id);
        assert!(probe_reason(&ftdi, &hid_config, None).is_some());
    }
}
