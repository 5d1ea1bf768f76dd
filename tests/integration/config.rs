//! Configuration errors a user meets: each names the key, the line and the column.

#[test]
fn a_config_error_gives_line_and_column() {
    let text = "[device]\nbaud = \"fast\"\n";
    let e = compassd_config::parse(text).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains(":2:8:") && msg.contains("device.baud"),
        "{msg}"
    );
    let e = compassd_config::parse("[output]\nnmea_tcp = \"127.0.0.1:10110\"\nbogus = 1\n")
        .unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains(":3:1:") && msg.contains("bogus"), "{msg}");
}
