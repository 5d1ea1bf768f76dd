//! USB HID transport: the frame byte stream cut into 64-byte reports.
//!
//! Report layout: `[report id][k][k stream bytes][padding to 64]`, with
//! `k <= 62`. Because the frame stream is self-delimiting, reassembly is
//! just concatenation: pass each report's stream bytes to the
//! [`Decoder`](crate::Decoder). No frame boundary needs to line up with a
//! report.

/// Size of every HID report, report id included.
pub const HID_REPORT_LEN: usize = 64;

/// Stream bytes one report can carry.
pub const HID_MAX_CHUNK: usize = HID_REPORT_LEN - 2;

/// Report id of device → host (input) reports.
pub const HID_REPORT_ID_IN: u8 = 0x01;

/// Report id of host → device (output) reports.
pub const HID_REPORT_ID_OUT: u8 = 0x02;

/// Cuts `stream` (one or more encoded frames) into reports with `report_id`.
/// The last report is zero padded. An empty stream gives no reports.
pub fn hid_reports(report_id: u8, stream: &[u8]) -> Vec<[u8; HID_REPORT_LEN]> {
    stream
        .chunks(HID_MAX_CHUNK)
        .map(|chunk| {
            let mut report = [0u8; HID_REPORT_LEN];
            report[0] = report_id;
            // chunk.len() <= 62, so the cast and the slice below are in range.
            report[1] = chunk.len() as u8;
            if let Some(dst) = report.get_mut(2..2 + chunk.len()) {
                dst.copy_from_slice(chunk);
            }
            report
        })
        .collect()
}

/// The stream bytes of a received report, or `None` if the report is
/// malformed (shorter than its length byte claims, or `k > 62`). The report
/// id is not checked; `report` may be shorter than 64 bytes if the OS
/// strips padding.
pub fn hid_report_stream_bytes(report: &[u8]) -> Option<&[u8]> {
    let k = usize::from(*report.get(1)?);
    if k > HID_MAX_CHUNK {
        return None;
    }
    report.get(2..2 + k)
}
