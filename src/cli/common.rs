//! The CLI's shared toolbox: the sensor configuration a recording's tool uses (`config_for`), the
//! warning for a recording of another sensor (`other_sensor`, printed by `warn_if_other_sensor`
//! and logged by the daemon), and the one progress bar (`bar`, `bar_with_eta`).

use crate::cli::{CliResult, Failure, SensorArgs};
use crate::config::SensorConfig;
use crate::recording::Recording;
use anyhow::anyhow;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::path::PathBuf;

/// The configuration named on the command line, or the one the recording carries.
pub(crate) fn config_for(
    arg: &Option<String>,
    calibration: &Option<PathBuf>,
    rec: &Recording,
) -> CliResult<(SensorConfig, crate::sensor::Values)> {
    let sa = SensorArgs {
        config: arg.clone().unwrap_or_default(),
        calibration: calibration.clone(),
    };
    let cfg = match arg {
        Some(_) => {
            let cfg = sa.load_config()?;
            warn_if_other_sensor(&cfg, rec);
            cfg
        }
        None => rec.config(),
    };
    let v = sa.values(&cfg)?;
    Ok((cfg, v))
}

/// A configuration given on the command line for a recording made with another sensor: the
/// markers may still be "identified", wrongly, so say it before the results mislead.
pub(crate) fn warn_if_other_sensor(cfg: &SensorConfig, rec: &Recording) {
    if let Some(w) = other_sensor(cfg, rec, "from --config, or from the main recording") {
        eprintln!("warning: {w}");
    }
}

/// The warning for a recording of another sensor than `cfg` (which `configured_by` chose), if it
/// is one: the offline tools print it, the daemon logs it.
pub(crate) fn other_sensor(
    cfg: &SensorConfig,
    rec: &Recording,
    configured_by: &str,
) -> Option<String> {
    let own = rec.config_ref();
    (own.id != cfg.id).then(|| {
        format!(
            "{}: the recording was made with sensor `{}` ({}), not `{}` ({}), whose \
             configuration is in use ({configured_by}); results with another sensor's \
             configuration are meaningless unless it is the same hardware",
            rec.dir().display(),
            own.id,
            own.name,
            cfg.id,
            cfg.name
        )
    })
}

/// A progress bar on a terminal, hidden otherwise (so logs and pipes stay clean): `msg [====> ]
/// pos/len unit`.
pub(crate) fn bar(len: u64, msg: &str, unit: &str) -> ProgressBar {
    styled(
        len,
        msg,
        &format!("{{msg}} [{{bar:40}}] {{pos}}/{{len}} {unit}"),
    )
}

/// [`bar`] with the estimated time left after the unit, for the long per-frame loops.
pub(crate) fn bar_with_eta(len: u64, msg: &str, unit: &str) -> ProgressBar {
    styled(
        len,
        msg,
        &format!("{{msg}} [{{bar:40}}] {{pos}}/{{len}} {unit} ({{eta}})"),
    )
}

fn styled(len: u64, msg: &str, template: &str) -> ProgressBar {
    let b = if std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr())
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) = ProgressStyle::with_template(template) {
        b.set_style(style.progress_chars("=> "));
    }
    b.set_message(msg.to_string());
    b
}

/// A recording whose manifest names a scene other than those in `want`: refused (it cannot give
/// what the calibration needs, and would fail later with a puzzling detection error), or with
/// `--force` (`force`: `None` for a command without one) warned. A recording without a scene (a
/// real sensor's) passes.
pub(crate) fn check_scene(
    rec: &Recording,
    want: &[&str],
    role: &str,
    force: Option<bool>,
) -> CliResult {
    let Some(scene) = rec.scene().filter(|s| !want.contains(s)) else {
        return Ok(());
    };
    let wanted = want
        .iter()
        .map(|w| format!("\"{w}\""))
        .collect::<Vec<_>>()
        .join(" or ");
    if force != Some(true) {
        return Err(Failure::usage(anyhow!(
            "{}: the recording's manifest says scene = \"{scene}\", but {role} needs a {wanted} \
             recording{}",
            rec.dir().display(),
            if force.is_some() {
                "; --force uses it anyway"
            } else {
                ""
            }
        )));
    }
    eprintln!(
        "warning: {}: scene \"{scene}\" is not a {} recording (--force)",
        rec.dir().display(),
        want.join(" or ")
    );
    Ok(())
}
