//! `compassd devices`: what is plugged in.

use std::time::Duration;

use compassd_host::transport;

/// `compassd devices`: serial ports and HID devices, marking those that answer like a compass module.
pub(crate) async fn list_devices() -> anyhow::Result<()> {
    let found = transport::list_devices(Duration::from_millis(300)).await;
    if found.is_empty() {
        println!("no serial ports or HID devices found");
    }
    for f in found {
        let mark = if f.answer.is_some() { "*" } else { " " };
        println!(
            "{mark} {:<24} {}{}",
            f.spec.to_string(),
            f.description,
            f.answer.map(|a| format!("  [{a}]")).unwrap_or_default()
        );
    }
    println!("(* = answered the device-info request)");
    Ok(())
}
