//! `compassd config`: the configuration file tools.

use std::path::PathBuf;

/// What `compassd config` does.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum ConfigCommand {
    /// Print a commented example configuration with every default.
    PrintDefault,
    /// Check a configuration file.
    Check(PathBuf),
}

/// `compassd config ...`.
pub(crate) fn config_command(action: ConfigCommand) -> anyhow::Result<()> {
    match action {
        ConfigCommand::PrintDefault => print!("{}", compassd_config::default_toml()),
        ConfigCommand::Check(file) => {
            let config = compassd_config::load(&file)?;
            super::check_mount(&config, Some(&file))?;
            println!("{}: ok", file.display());
            // What the estimator is told of the GNSS antenna: `antenna_m = [0, 0, 0]` reads as a declaration
            // but is not one (it has always meant "estimate it").
            println!(
                "antenna: {}",
                compassd_core::status::antenna_declaration_text(config.installation.antenna())
            );
        }
    }
    Ok(())
}
