//! The `gelstereo` command line: argument parsing, and one module per group of subcommands. This is
//! the binary's edge, so errors are `anyhow` here, carrying an exit code: 2 for bad input the user
//! must fix (configuration, arguments), 1 for a failure while working.

mod calibrate;
mod common;
mod convert;
mod csv;
mod detect;
mod evaluate;
mod pixels;
pub mod run;
mod simulate;

use crate::calibration::CalibrationFile;
use crate::config::SensorConfig;
use crate::geometry::StereoModel;
use crate::sensor::Values;
use anyhow::{anyhow, Context};
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

/// `--version`: the crate's version, the commit, the ROS 2 distribution and the features.
pub fn version() -> &'static str {
    static TEXT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    TEXT.get_or_init(|| {
        #[cfg(feature = "ros")]
        let ros = format!("ROS 2 {}", crate::ros::distribution());
        #[cfg(not(feature = "ros"))]
        let ros = "no ROS 2 node (MCAP recording only)".to_string();
        let features: Vec<&str> = [
            ("ros-humble", cfg!(feature = "ros-humble")),
            ("ros-iron", cfg!(feature = "ros-iron")),
            ("ros-jazzy", cfg!(feature = "ros-jazzy")),
            ("ros-kilted", cfg!(feature = "ros-kilted")),
            ("v4l2", cfg!(feature = "v4l2")),
        ]
        .into_iter()
        .filter_map(|(f, on)| on.then_some(f))
        .collect();
        format!(
            "{} (commit {}, {ros}, features: {})",
            env!("CARGO_PKG_VERSION"),
            env!("GELSTEREO_COMMIT"),
            if features.is_empty() {
                "none".to_string()
            } else {
                features.join(" ")
            }
        )
    })
}

/// The log filter when neither `--log` nor `RUST_LOG` gives one (the `Cli::log` documentation
/// says why the DDS stack's targets are quieter).
pub const DEFAULT_LOG_FILTER: &str =
    "info,rustdds=error,rustdds::discovery::discovery_db=off,ros2_client=error";

#[derive(Parser, Debug)]
#[command(
    name = "gelstereo",
    version = version(),
    about = "Calibrated 3D tactile point clouds from GelStereo-type sensors"
)]
pub struct Cli {
    /// Log filter (also read from RUST_LOG), e.g. `info` or `gelstereo=debug`. The DDS stack is
    /// quiet by default: RustDDS logs routine discovery at info and every large datagram at warn;
    /// its discovery database's errors are off, since ros2-client's own `/clock` reader
    /// (builtin_interfaces/Time) always conflicts with the node's (rosgraph_msgs/Clock).
    #[arg(long, global = true, default_value = DEFAULT_LOG_FILTER)]
    pub log: String,
    #[command(subcommand)]
    pub command: Command,
}

/// The sensor configuration and calibration shared by most subcommands.
#[derive(clap::Args, Debug, Clone)]
pub struct SensorArgs {
    /// Sensor configuration: a TOML file, or a built-in design name (tip, palm2, palm1, biotip).
    #[arg(long, short = 'c', default_value = "tip")]
    pub config: String,
    /// Calibration file to apply over the configuration's nominal values.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Pixel pairs (`ul,vl,ur,vr` CSV) to 3D points (`x,y,z,gap` in mm, left camera frame).
    Reconstruct(pixels::ReconstructArgs),
    /// 3D points (`x,y,z` CSV, mm, left camera frame) to pixel pairs (`ul,vl,ur,vr`).
    Project(pixels::ProjectArgs),
    /// Summarise a sensor configuration: cameras, layers, values, markers, calibration bounds.
    Info(pixels::InfoArgs),
    /// Detect, identify and track the markers of a recording: `frame,id,ul,vl,ur,vr` CSV and
    /// optional overlay images.
    Detect(detect::DetectArgs),
    /// Convert a run of the independent simulation harness (`../shared/harness`) into a
    /// recording, with a sensor configuration from its geometry and the design's nominal values.
    Convert(convert::ConvertArgs),
    /// Render a simulated sensor scene (rest, press, checkerboard, air, probe) into a recording.
    Simulate(simulate::SimulateArgs),
    /// Calibration: in-air stereo (`calibrate stereo`), refractive from boards (`calibrate ummr`)
    /// or from the markers at rest (`calibrate mbsc`).
    #[command(subcommand)]
    Calibrate(calibrate::CalibrateCommand),
    /// The paper's accuracy table on a probe recording (TTM, CPAM, UMMR, MBSC, oracle), by depth
    /// and region, with SVG plots.
    Evaluate(evaluate::EvaluateArgs),
    /// The daemon: frames from a source (simulated sensor by default, a recording, cameras),
    /// calibrated 3D marker clouds to the outputs, until SIGINT/SIGTERM.
    Run(run::RunArgs),
    /// List Video4Linux cameras and their formats (needs the `v4l2` feature).
    Devices(run::DevicesArgs),
}

/// An error with the exit code it should produce.
#[derive(Debug)]
pub struct Failure {
    pub code: u8,
    pub error: anyhow::Error,
}

impl Failure {
    /// Bad input the user must fix: exit code 2.
    pub fn usage(error: impl Into<anyhow::Error>) -> Self {
        Self {
            code: 2,
            error: error.into(),
        }
    }
}

impl<E: Into<anyhow::Error>> From<E> for Failure {
    fn from(e: E) -> Self {
        Self {
            code: 1,
            error: e.into(),
        }
    }
}

pub type CliResult<T = ()> = Result<T, Failure>;

impl SensorArgs {
    /// The configuration, with exit code 2 on any problem in it.
    pub fn load_config(&self) -> CliResult<SensorConfig> {
        SensorConfig::load_or_builtin(&self.config).map_err(Failure::usage)
    }

    /// The geometry values: the calibration file's, or the configuration's nominal ones.
    pub fn values(&self, cfg: &SensorConfig) -> CliResult<Values> {
        match &self.calibration {
            None => Ok(cfg.values.clone()),
            Some(p) => Ok(CalibrationFile::read_checked(p, cfg)
                .map_err(Failure::usage)?
                .1),
        }
    }

    /// Configuration, the chosen values ([`Self::values`]) and the model at them.
    pub fn load_model(&self) -> CliResult<(SensorConfig, Values, StereoModel)> {
        let cfg = self.load_config()?;
        let values = self.values(&cfg)?;
        let model = cfg.model_at(&values).map_err(|e| {
            Failure::usage(anyhow::anyhow!(
                "{}: the calibrated values do not give a valid sensor: {e}",
                self.calibration
                    .as_deref()
                    .unwrap_or(std::path::Path::new("?"))
                    .display()
            ))
        })?;
        Ok((cfg, values, model))
    }
}

/// A count of frames that must be at least 1 (clap's parser for `--frames`-like flags).
pub(crate) fn frame_count(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// A count of rest frames to average, 1 to [`crate::limits::MAX_REST_FRAMES`] (clap's parser for
/// `--frames`, `--rest-frames`): every frame is held until the average, each costing memory per
/// marker.
pub(crate) fn rest_frame_count(s: &str) -> Result<usize, String> {
    let max = crate::limits::MAX_REST_FRAMES;
    match frame_count(s)? {
        n if n > max => Err(format!("{n} is more than {max}")),
        n => Ok(n),
    }
}

/// Refuses (exit code 2) an output that is a file, or a non-empty directory that is not a
/// recording, unless `force`: a mistyped `--out .` or `--out ~/data` would otherwise get a
/// manifest, frames/ and truth/ mixed into the user's files. A recording there is replaced only
/// with `force`, and refused by name without it.
pub(crate) fn check_out_dir(dir: &std::path::Path, force: bool) -> CliResult {
    if !dir.exists() {
        return Ok(());
    }
    if !dir.is_dir() {
        return Err(Failure::usage(anyhow!(
            "{}: exists and is not a directory",
            dir.display()
        )));
    }
    if force {
        return Ok(());
    }
    if dir.join("manifest.json").exists() {
        return Err(Failure::usage(anyhow!(
            "{}: already holds a recording (use --force to replace it)",
            dir.display()
        )));
    }
    let mut entries = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot read", dir.display()))
        .map_err(Failure::usage)?;
    if entries.next().is_some() {
        return Err(Failure::usage(anyhow!(
            "{}: is not empty and holds no recording; choose a new or empty directory, or add \
             --force to write the recording into it",
            dir.display()
        )));
    }
    Ok(())
}

/// The configuration's TOML text: the file's, or the built-in one's (the same rule as
/// [`SensorConfig::load_or_builtin`]: a file of that name wins).
pub(crate) fn config_text(arg: &str) -> CliResult<String> {
    let p = std::path::Path::new(arg);
    if !p.exists() {
        if let Some(t) = SensorConfig::builtin_text(arg) {
            return Ok(t.to_string());
        }
    }
    crate::limits::read_to_string(p, crate::limits::MAX_CONFIG_BYTES)
        .map_err(|e| Failure::usage(anyhow::anyhow!("{}: cannot read: {e}", p.display())))
}

/// The stderr log's filter, which `--ros-args --log-level` and `--disable-stdout-logs` change
/// once the daemon has read them.
type LogReload =
    tracing_subscriber::reload::Handle<tracing_subscriber::EnvFilter, tracing_subscriber::Registry>;
static LOG_FILTER: std::sync::OnceLock<(LogReload, String)> = std::sync::OnceLock::new();

fn init_logging(filter: &str) {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    use tracing_subscriber::Layer;
    let filter = std::env::var("RUST_LOG").unwrap_or_else(|_| filter.to_string());
    let (reloadable, handle) =
        tracing_subscriber::reload::Layer::new(tracing_subscriber::EnvFilter::new(&filter));
    let stderr = tracing_subscriber::fmt::layer()
        // Colour only for a person at a terminal, not in journald or a test's captured stderr.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(|| crate::pipeline::log::LogWriter)
        .log_internal_errors(false)
        .with_filter(reloadable);
    let registry = tracing_subscriber::registry().with(stderr);
    // Records for /rosout (forwarded only once a node is attached; never the DDS stack's).
    #[cfg(feature = "ros")]
    let registry = registry.with(crate::ros::rosout::RosoutLayer.with_filter(
        tracing_subscriber::EnvFilter::new("info,rustdds=off,ros2_client=off"),
    ));
    let _ = registry.try_init();
    let _ = LOG_FILTER.set((handle, filter));
}

/// Applies `--ros-args --log-level` (our targets at that level) and `--disable-stdout-logs`
/// to the stderr log.
pub(crate) fn set_log_level(level: Option<&str>, stdout: bool) {
    let Some((handle, base)) = LOG_FILTER.get() else {
        return;
    };
    let text = match (stdout, level) {
        (false, _) => "off".to_string(),
        (true, Some(l)) => format!("{base},gelstereo={l}"),
        (true, None) => return,
    };
    let _ = handle.reload(tracing_subscriber::EnvFilter::new(text));
}

/// The error and its causes, leaving out a cause whose text the message already contains (our
/// error types write their source into their own message).
fn error_text(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let c = cause.to_string();
        if text.is_empty() {
            text = c;
        } else if !text.contains(&c) {
            text = format!("{text}: {c}");
        }
    }
    text
}

/// Sets SIGPIPE back to the default action (terminate quietly) and returns the previous one.
/// Rust ignores SIGPIPE before `main`, so a write to a closed pipe (`gelstereo reconstruct ... |
/// head -1`) becomes an EPIPE error, and a panic in `println!`/`eprintln!`; the offline tools are
/// filters and should end as `cat` does.
fn default_sigpipe() -> libc::sighandler_t {
    // SAFETY: signal() with SIG_DFL has no preconditions; this runs before any thread starts.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) }
}

/// Whether an error comes from writing to a closed pipe (only possible while SIGPIPE is ignored).
fn broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// Holds (`true`) or releases SIGTERM and SIGINT for this thread, and for the threads it starts
/// while they are held. The daemon holds them from its first statement until its handlers are in
/// place ([`run::run`]), so that a stop however early is a drain and exit 0, not a death by
/// signal; a signal that came meanwhile is delivered on release (to the handler, or, for the
/// other commands, which release them at once, with its default action).
pub(crate) fn hold_stop_signals(hold: bool) {
    // SAFETY: sigemptyset/sigaddset on a local set, then pthread_sigmask of this thread with a
    // valid set and no old-set pointer.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGTERM);
        libc::sigaddset(&mut set, libc::SIGINT);
        let how = if hold {
            libc::SIG_BLOCK
        } else {
            libc::SIG_UNBLOCK
        };
        libc::pthread_sigmask(how, &set, std::ptr::null_mut());
    }
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    hold_stop_signals(true);
    let inherited_sigpipe = default_sigpipe();
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            hold_stop_signals(false);
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(2)
            } else {
                ExitCode::SUCCESS // --help, --version
            };
        }
    };
    if !matches!(cli.command, Command::Run(_)) {
        hold_stop_signals(false);
    }
    if matches!(cli.command, Command::Run(_)) {
        // The daemon keeps SIGPIPE ignored: under systemd a restarted journald closes its stdout
        // stream, which must not kill it (systemd's IgnoreSIGPIPE has the same intent).
        // SAFETY: as in default_sigpipe; restores the disposition that was in place at start-up.
        unsafe { libc::signal(libc::SIGPIPE, inherited_sigpipe) };
    }
    init_logging(&cli.log);
    let result = match cli.command {
        Command::Reconstruct(a) => pixels::reconstruct(a),
        Command::Project(a) => pixels::project(a),
        Command::Info(a) => pixels::info(a),
        Command::Simulate(a) => simulate::simulate(a),
        Command::Convert(a) => convert::convert(a),
        Command::Detect(a) => detect::detect(a),
        Command::Calibrate(c) => calibrate::calibrate(c),
        Command::Evaluate(a) => evaluate::evaluate(a),
        Command::Run(a) => run::run(a),
        Command::Devices(a) => run::devices(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // The reader went away (only seen by the daemon, which ignores SIGPIPE): nothing to say.
        Err(f) if broken_pipe(&f.error) => ExitCode::from(f.code),
        Err(f) => {
            crate::pipeline::log::print_err(&format!("error: {}", error_text(&f.error)));
            ExitCode::from(f.code)
        }
    }
}
