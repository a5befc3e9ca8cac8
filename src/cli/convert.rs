//! `convert`: a run of the independent simulation harness into a gelstereo recording
//! (`recording::harness`).

use super::{CliResult, Failure};
use crate::recording::harness::{self, HarnessError};
use anyhow::{anyhow, Context};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct ConvertArgs {
    /// The harness run: a directory with `scene.json`, `frames/` and `truth/`
    /// (`python ../shared/harness/sim.py --out DIR ...`).
    pub input: PathBuf,
    /// The recording to write.
    #[arg(long, short = 'o')]
    pub out: PathBuf,
    /// Also write the sensor configuration (TOML) here.
    #[arg(long)]
    pub config_out: Option<PathBuf>,
    /// Convert at most this many frames.
    #[arg(long, value_parser = super::frame_count)]
    pub frames: Option<usize>,
    /// Replace a recording at `--out` and a file at `--config-out`.
    #[arg(long)]
    pub force: bool,
}

pub fn convert(a: ConvertArgs) -> CliResult {
    let max = a.frames.unwrap_or(harness::MAX_FRAMES);
    super::check_out_dir(&a.out, a.force)?;
    // Refused before anything is converted: a configuration the user has edited since is theirs.
    if let Some(p) = a.config_out.as_ref().filter(|p| p.exists() && !a.force) {
        return Err(Failure::usage(anyhow!(
            "--config-out {}: exists (use --force to replace it)",
            p.display()
        )));
    }
    let done =
        harness::convert(&a.input, &a.out, max, a.force, |_, _| {}).map_err(|e| match e {
            // Bad input (a file that is not a harness run, a frame that does not decode) is the
            // user's to fix; a recording that cannot be written is a failure while working.
            HarnessError::Recording(e) => Failure::from(e),
            e => Failure::usage(e),
        })?;
    if let Some(p) = &a.config_out {
        std::fs::write(p, &done.config)
            .with_context(|| format!("{}: cannot write the configuration", p.display()))?;
    }
    eprintln!(
        "converted {} {} frame(s) into {}",
        done.frames,
        done.scene,
        a.out.display()
    );
    Ok(())
}
