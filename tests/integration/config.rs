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

/// `installation.antenna_at_module` (issue "0 when the antenna is at the module"): `config check` says what the
/// estimator is told of the GNSS antenna, an old config's `antenna_m = [0, 0, 0]` still "estimated"; the module
/// and a non-zero `antenna_m` both is refused with exit 78 naming both keys, by `config check` and by a command
/// that reads the file at start.
#[test]
fn config_check_says_how_the_antenna_is_declared_and_refuses_two_places() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, installation: &str, command: &[&str]| {
        let path = dir.path().join(name);
        std::fs::write(&path, format!("[installation]\n{installation}")).unwrap();
        let mut args: Vec<std::ffi::OsString> = command.iter().map(Into::into).collect();
        args.push(path.into_os_string());
        crate::qa_cli::run_of(&args)
    };
    for (name, installation, said) in [
        (
            "old.toml",
            "antenna_m = [0.0, 0.0, 0.0]\n",
            "antenna: estimated (not declared)\n",
        ),
        ("absent.toml", "", "antenna: estimated (not declared)\n"),
        (
            "module.toml",
            "antenna_m = [0.0, 0.0, 0.0]\nantenna_at_module = true\n",
            "antenna: declared at the module\n",
        ),
        (
            "roof.toml",
            "antenna_m = [-1.2, 0.0, -1.0]\n",
            "antenna: declared -1.2, 0, -1 m (forward, starboard, down)\n",
        ),
    ] {
        let (code, out, err) = run(name, installation, &["config", "check"]);
        assert_eq!(code, Some(0), "{name}: {err}");
        assert!(out.ends_with(&format!(": ok\n{said}")), "{name}: {out}");
    }
    let both = "antenna_m = [-1.2, 0.0, -1.0]\nantenna_at_module = true\n";
    for command in [&["config", "check"][..], &["status", "--config"]] {
        let (code, _, err) = run("both.toml", both, command);
        assert_eq!(code, Some(78), "{command:?}: {err}");
        assert!(
            err.contains("both.toml:3:21: installation.antenna_at_module")
                && err.contains("`installation.antenna_m`"),
            "{command:?}: {err}"
        );
    }
}
