//! `run`: the daemon. Builds the configuration (file, then command-line overrides), the outputs,
//! and runs [`crate::pipeline::run`] until SIGINT or SIGTERM, which drain and exit 0. A source
//! that ends (a replay) without a single cloud published exits 1, saying why. Talks to
//! systemd (`Type=notify`) when `NOTIFY_SOCKET` is set: READY=1, WATCHDOG=1, STATUS=, STOPPING=1.
//! `devices`: lists Video4Linux cameras.

use super::{CliResult, Failure};
use crate::pipeline::config::{DaemonConfig, RawDaemonConfig, EMBEDDED};
use crate::pipeline::log::{health_line, source_text, LogOutput};
use crate::pipeline::output::{Command, Health, MarkerCloud, Output, OutputError};
use anyhow::anyhow;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Daemon configuration (TOML; see config/daemon.toml). Default: the embedded one (the
    /// simulated Tip sensor).
    #[arg(long, short = 'c')]
    pub config: Option<PathBuf>,
    /// Frame source, overriding the configuration's: `sim` or `replay` (with a recording
    /// directory).
    #[arg(long)]
    pub source: Option<String>,
    /// Sensor: a built-in name (tip, palm2, palm1, biotip) or a sensor configuration file.
    #[arg(long)]
    pub sensor: Option<String>,
    /// Replay as fast as possible instead of in real time.
    #[arg(long)]
    pub fast: bool,
    /// Replay in a loop.
    #[arg(long = "loop")]
    pub looped: bool,
    /// Header stamps of a replay: `recorded` (the recording's own time stamps, counted from
    /// 1970-01-01; the default with --fast) or `now` (when each frame is read; the default in
    /// real time).
    #[arg(long, value_parser = ["recorded", "now"])]
    pub stamps: Option<String>,
    /// Calibration file (default: the state directory's `<sensor id>.json`).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// A calibration file the start-up self-calibration refines rather than replaces (one from
    /// `gelstereo calibrate ummr --rest`: boards pressed at a tilt and many rest frames); read
    /// only. Needed on flat designs: a few rest frames cannot pin their plate's distance against
    /// its index.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Record the published messages to an MCAP file.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Do not start the ROS 2 node (publish to the log, and to `--record`, only).
    #[arg(long)]
    pub no_ros: bool,
    /// Print the documented example configuration (config/daemon.toml: every key with its
    /// default and range) and exit.
    #[arg(long, exclusive = true)]
    pub print_config: bool,
    /// The recording directory for `--source replay`.
    pub dir: Option<PathBuf>,
    /// ROS 2 arguments as launch passes them (`--ros-args -r __ns:=/left -r __node:=tip`);
    /// everything after `--ros-args` goes to the ROS node.
    #[arg(long = "ros-args", num_args = 0.., allow_hyphen_values = true)]
    pub ros_args: Option<Vec<String>>,
}

#[derive(clap::Args, Debug)]
pub struct DevicesArgs {}

/// The `--ros-args` sections of the command line (clap takes `--ros-args` itself; RosArgs
/// parses whole `--ros-args ...` sections).
fn ros_args_of(args: &RunArgs) -> Vec<String> {
    match &args.ros_args {
        Some(tail) => std::iter::once("--ros-args".to_string())
            .chain(tail.iter().cloned())
            .collect(),
        None => Vec::new(),
    }
}

/// The configuration: the file (or the embedded default), then the ROS parameters of
/// `--ros-args` (`--params-file`, `-p`; see `ros::params`), then this command's flags; exit code
/// 2 on any problem, naming the file (or parameter) and key.
pub fn load_config(args: &RunArgs) -> CliResult<DaemonConfig> {
    let ros = crate::ros::RosArgs::parse(&ros_args_of(args)).map_err(|e| {
        // `--source replay --ros-args ... DIR`: the directory went to ROS, which names it as an
        // unknown ROS argument; say where it belongs instead.
        if args.source.as_deref() == Some("replay") && args.dir.is_none() {
            Failure::usage(anyhow!(
                "--source replay needs a recording directory (everything after --ros-args goes \
                 to ROS: give the directory before --ros-args; {e})"
            ))
        } else {
            Failure::usage(e)
        }
    })?;
    let (text, path) = match &args.config {
        Some(p) => (
            crate::config::error::ConfigError::read_text(p)
                .map_err(|e| Failure::usage(config_hint(e, p)))?,
            p.clone(),
        ),
        None => (String::new(), PathBuf::from(EMBEDDED)),
    };
    let mut table: toml::Table = toml::from_str(&text)
        .map_err(|e| Failure::usage(crate::config::error::ConfigError::toml(&path, &text, &e)))?;
    // The node's names decide which parameter-file sections are ours.
    let raw_ros = RawDaemonConfig::from_toml(&text, &path)
        .map_err(Failure::usage)?
        .ros;
    let names = crate::ros::NodeNames::resolve(&raw_ros, &ros).map_err(Failure::usage)?;
    let overrides = crate::ros::params::overrides(&ros, &names).map_err(Failure::usage)?;
    let (_, origins) = crate::ros::params::apply(&mut table, &overrides).map_err(Failure::usage)?;
    let mut raw: RawDaemonConfig = toml::Value::Table(table).try_into().map_err(|e| {
        Failure::usage(anyhow!(
            "{}: with the ROS parameters of --ros-args: {e}",
            path.display()
        ))
    })?;
    match (args.source.as_deref(), &args.dir) {
        (Some("replay"), Some(dir)) => {
            // The directory came from the command line: say so, not "<embedded default>".
            if !dir.is_dir() {
                return Err(Failure::usage(anyhow!(
                    "--source replay {}: {}",
                    dir.display(),
                    if dir.exists() {
                        "not a directory (a recording is a directory)"
                    } else {
                        "no such recording directory"
                    }
                )));
            }
            // Its problems are the argument's, not the configuration file's `source.path`.
            if let Err(e) = crate::recording::Recording::open(dir) {
                return Err(Failure::usage(anyhow!("--source replay: {e}")));
            }
            // Keys of the old kind would be "does not apply"; a new source starts clean.
            raw.source = crate::pipeline::config::RawSource {
                kind: Some("replay".into()),
                path: Some(absolute(dir)),
                ..Default::default()
            };
        }
        (Some("replay"), None) => {
            return Err(Failure::usage(anyhow!(
                "--source replay needs a recording directory{}",
                if args.ros_args.as_ref().is_some_and(|a| !a.is_empty()) {
                    " (everything after --ros-args goes to ROS: give the directory before \
                     --ros-args)"
                } else {
                    ""
                }
            )))
        }
        (Some("sim"), None) => {
            if raw.source.kind.as_deref() != Some("sim") && raw.source.kind.is_some() {
                raw.source = Default::default();
            }
            raw.source.kind = Some("sim".into());
        }
        (Some("sim"), Some(d)) => {
            return Err(Failure::usage(anyhow!(
                "--source sim takes no directory (got {})",
                d.display()
            )))
        }
        (Some(other), _) => {
            return Err(Failure::usage(anyhow!(
                "--source: unknown source `{other}` (expected sim or replay; cameras are \
                 configured in the file's [source] table)"
            )))
        }
        (None, Some(dir)) => {
            return Err(Failure::usage(anyhow!(
                "{}: a directory needs --source replay",
                dir.display()
            )))
        }
        (None, None) => {}
    }
    if args.fast || args.looped || args.stamps.is_some() {
        if raw.source.kind.as_deref() != Some("replay") {
            return Err(Failure::usage(anyhow!(
                "--fast, --loop and --stamps apply to a replay source"
            )));
        }
        if let Some(st) = &args.stamps {
            raw.source.stamps = Some(st.clone());
        }
        if args.fast {
            raw.source.pace = Some("fast".into());
        }
        if args.looped {
            raw.source.looped = Some(true);
        }
    }
    let mut sensor = None;
    if let Some(s) = &args.sensor {
        // Its problems are the argument's, not the configuration file's `sensor` key; a file
        // given here is relative to the working directory, not to the configuration's folder.
        // Loaded once, here: validation uses it as loaded.
        match crate::pipeline::config::sensor_value(s) {
            Ok(c) => sensor = Some(c),
            Err(reason) => return Err(Failure::usage(anyhow!("--sensor: {reason}"))),
        }
        raw.sensor = Some(if Path::new(s).exists() {
            absolute(Path::new(s)).to_string_lossy().into_owned()
        } else {
            s.clone()
        });
    }
    if let Some(c) = &args.calibration {
        raw.calibration_file = Some(absolute(c));
    }
    if let Some(r) = &args.reference {
        raw.startup.reference = Some(absolute(r));
    }
    if let Some(r) = &args.record {
        raw.record = Some(absolute(r));
    }
    if args.no_ros {
        raw.ros.enabled = false;
    }
    DaemonConfig::validate_with_sensor(raw, &path, sensor)
        .map_err(|e| Failure::usage(with_origins(e, &origins)))
}

/// A configuration error whose keys were set by ROS parameters says so, naming where.
fn with_origins(
    e: crate::config::error::ConfigError,
    origins: &[(String, String)],
) -> crate::config::error::ConfigError {
    match e {
        crate::config::error::ConfigError::Invalid { file, problems } => {
            let problems = problems
                .into_iter()
                .map(|mut p| {
                    if let Some((_, o)) = origins.iter().rev().find(|(k, _)| *k == p.key) {
                        p.reason = format!("{} (set by {o})", p.reason);
                    }
                    p
                })
                .collect();
            crate::config::error::ConfigError::Invalid { file, problems }
        }
        other => other,
    }
}

/// A daemon configuration that cannot be found: `config/daemon.toml` is README's example, which
/// exists only in a checkout; say where else the documented example comes from.
fn config_hint(e: crate::config::ConfigError, p: &Path) -> anyhow::Error {
    match &e {
        crate::config::ConfigError::Read { source, .. }
            if source.kind() == std::io::ErrorKind::NotFound =>
        {
            anyhow!(
                "{e} ({} is not there; `config/daemon.toml` is the example in a gelstereo \
                 checkout: `gelstereo run --print-config > daemon.toml` writes the same documented \
                 example, and `gelstereo run` without --config runs the embedded default)",
                p.display()
            )
        }
        _ => e.into(),
    }
}

/// The documented example configuration (`config/daemon.toml`), built in.
pub const EXAMPLE_CONFIG: &str = include_str!("../../config/daemon.toml");

/// A replayed recording made with another sensor than the configured one: its markers may still
/// be "identified", wrongly, and the clouds would mislead without a word. The offline tools'
/// warning ([`super::common::other_sensor`]), logged.
fn log_if_replaying_other_sensor(cfg: &DaemonConfig) {
    let crate::pipeline::config::SourceConfig::Replay(r) = &cfg.source else {
        return;
    };
    // An unreadable recording is the source's error to report, with its own context.
    let Ok(rec) = crate::recording::Recording::open(&r.dir) else {
        return;
    };
    if let Some(w) =
        super::common::other_sensor(&cfg.sensor, &rec, "--sensor or the file's `sensor`")
    {
        tracing::warn!("{w}");
    }
}

/// The daemon saves its calibration where it reads the last good one: another sensor's file, or
/// the reference calibration, there would be replaced (kept only as `.prev`), so that path is
/// refused before it starts.
fn refuse_another_sensors_calibration(cfg: &DaemonConfig) -> CliResult {
    let p = &cfg.calibration_file;
    // A directory or a device there can be neither read as the last good calibration nor
    // replaced by a fresh one (`/dev/zero` would have been "kept as /dev/zero.unreadable").
    if p.exists() {
        if let Some(why) = crate::limits::not_a_file(p) {
            return Err(Failure::usage(anyhow!(
                "{}: the calibration file (--calibration, calibration_file) {why}",
                p.display()
            )));
        }
    }
    if !cfg.persist || !p.exists() {
        return Ok(());
    }
    if cfg
        .reference
        .as_ref()
        .is_some_and(|r| same_file(&r.path, p))
    {
        return Err(Failure::usage(anyhow!(
            "{}: the reference calibration is also the daemon's calibration file, which it \
             overwrites with every fresh self-calibration; give `--calibration` (or \
             `calibration_file`) another path",
            p.display()
        )));
    }
    match crate::calibration::CalibrationFile::read(p) {
        Err(e) => {
            // Starting matters more: a fresh calibration replaces it, and the file is kept
            // beside it (`.unreadable`), so nothing is lost.
            tracing::warn!(
                "{e}; a fresh self-calibration will replace it, keeping it as {}.unreadable",
                p.display()
            );
            Ok(())
        }
        Ok(f) if f.sensor_id != cfg.sensor.id => Err(Failure::usage(anyhow!(
            "{}: this calibration file is for sensor `{}`, not `{}` (the configured sensor), and \
             the daemon would replace it with its own calibration; give `--calibration` another \
             path, or `--sensor` the configuration of that sensor",
            p.display(),
            f.sensor_id,
            cfg.sensor.id
        ))),
        _ => Ok(()),
    }
}

/// Whether two paths name one file (either may not exist yet).
fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}

/// Command-line paths are relative to the working directory, not to the configuration file.
fn absolute(p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        std::env::current_dir()
            .map(|d| d.join(p))
            .unwrap_or_else(|_| p.to_path_buf())
    }
}

/// Every output of the daemon. Commands from outputs (ROS services) go to `cmd_tx`.
pub fn build_outputs(
    cfg: &DaemonConfig,
    cmd_tx: &mpsc::Sender<Command>,
    ros_args: &[String],
) -> CliResult<Vec<Box<dyn Output>>> {
    let mut outputs: Vec<Box<dyn Output>> = vec![Box::new(LogOutput::new())];
    // Parsed even when ROS is off, so a launch file's mistake is an error, not silently ignored.
    let args = crate::ros::RosArgs::parse(ros_args).map_err(Failure::usage)?;
    let names = crate::ros::NodeNames::resolve(&cfg.ros, &args).map_err(Failure::usage)?;
    // Remaps that match none of the node's names are refused even without a node; the
    // recording uses the remapped names.
    let topics = names.topics(&args).map_err(Failure::usage)?;
    if let Some(logger) = args
        .logger_levels
        .iter()
        .map(|(l, _)| l)
        .find(|l| **l != names.logger_name() && **l != names.node)
    {
        return Err(Failure::usage(anyhow!(
            "--ros-args --log-level {logger}:=...: no logger of that name (this node's is {})",
            names.logger_name()
        )));
    }
    let level = args
        .logger_levels
        .last()
        .map(|(_, l)| *l)
        .or(args.log_level);
    super::set_log_level(level.map(|l| l.tracing()), args.stdout != Some(false));
    let rig = &cfg.sensor.rig;
    #[cfg(feature = "ros")]
    if cfg.ros.enabled {
        let args = crate::ros::RosArgs {
            log_level: level,
            ..args.clone()
        };
        let node = crate::ros::RosNode::new(cfg, &args, cmd_tx.clone()).map_err(|e| match e {
            crate::ros::RosError::Dds(_) => Failure::from(anyhow!("ROS 2 node: {e}")),
            // Names, remaps, parameters and the environment are the user's to fix.
            _ => Failure::usage(anyhow!("ROS 2 node: {e}")),
        })?;
        outputs.push(Box::new(node));
    }
    #[cfg(not(feature = "ros"))]
    if cfg.ros.enabled {
        let _ = cmd_tx;
        tracing::warn!("built without the `ros` feature: publishing to the log only");
    }
    if let Some(p) = &cfg.record {
        let rec = crate::ros::McapRecorder::create(p, &cfg.ros, &names, &topics, rig)
            .map_err(|e| anyhow!("{e}"))?;
        outputs.push(Box::new(rec));
    }
    // ---- end of the ROS 2 and MCAP outputs ----
    // Last, so that READY=1 follows the first cloud's publication by every other output.
    if let Some(n) = Notifier::from_env() {
        outputs.push(Box::new(n));
    }
    Ok(outputs)
}

pub fn run(args: RunArgs) -> CliResult {
    if args.print_config {
        super::hold_stop_signals(false);
        use std::io::Write;
        std::io::stdout().write_all(EXAMPLE_CONFIG.as_bytes())?;
        return Ok(());
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| anyhow!("cannot start the async runtime: {e}"))?;
    // The handlers come first: from here on a SIGTERM or SIGINT, however early (reading the
    // configuration, starting ROS), is held and drains the pipeline as soon as it runs, exit 0.
    // One that came before them (SIGTERM and SIGINT are held from main's first statement) is
    // delivered to them when released.
    let (mut term, mut int) = {
        use tokio::signal::unix::{signal, SignalKind};
        let _in_runtime = rt.enter();
        let handlers = match (
            signal(SignalKind::terminate()),
            signal(SignalKind::interrupt()),
        ) {
            (Ok(t), Ok(i)) => (t, i),
            (Err(e), _) | (_, Err(e)) => {
                return Err(Failure::from(anyhow!("cannot handle SIGTERM/SIGINT: {e}")))
            }
        };
        super::hold_stop_signals(false);
        handlers
    };
    let cfg = load_config(&args)?;
    log_if_replaying_other_sensor(&cfg);
    refuse_another_sensors_calibration(&cfg)?;
    let ros_args = ros_args_of(&args);
    let (cmd_tx, cmd_rx) = mpsc::channel(16);
    let outputs = build_outputs(&cfg, &cmd_tx, &ros_args)?;
    let summary = rt.block_on(async move {
        let shutdown = async move {
            tokio::select! {
                _ = int.recv() => tracing::info!("SIGINT"),
                _ = term.recv() => tracing::info!("SIGTERM"),
            }
            notify("STOPPING=1\nSTATUS=draining");
        };
        let r = crate::pipeline::run(cfg, outputs, cmd_rx, shutdown).await;
        drop(cmd_tx);
        r
    });
    // A thread the drain gave up on must not hold the exit (the runtime would wait for it).
    rt.shutdown_timeout(Duration::from_millis(100));
    match summary {
        Ok(s) if s.source_ended && s.frames_published == 0 => {
            // A robot stack waiting for clouds must see that none will come, and why.
            let why = s.startup_failure.unwrap_or_else(|| {
                format!(
                    "the source ended with the start-up's rest frames ({} frames captured, {} \
                     skipped)",
                    s.frames_captured, s.frames_skipped
                )
            });
            Err(Failure::from(anyhow!(
                "the source ended and no point cloud was published: {why}"
            )))
        }
        Ok(s) => {
            crate::pipeline::log::print_err(&format!(
                "{} frames captured, {} published, {} dropped, {} skipped; calibration {} ({})",
                s.frames_captured,
                s.frames_published,
                s.frames_dropped,
                s.frames_skipped,
                s.calibration.method,
                source_text(s.calibration.source)
            ));
            Ok(())
        }
        Err(e) if e.is_bad_input() => Err(Failure::usage(e)),
        Err(e) => Err(Failure::from(e)),
    }
}

/// `devices`: the cameras and their formats.
pub fn devices(_args: DevicesArgs) -> CliResult {
    #[cfg(feature = "v4l2")]
    {
        let text = crate::source::v4l2::list_devices().map_err(|e| anyhow!("{e}"))?;
        print!("{text}");
        Ok(())
    }
    #[cfg(not(feature = "v4l2"))]
    Err(Failure::usage(anyhow!(
        "this gelstereo was built without the `v4l2` feature: rebuild with \
         `cargo build --features v4l2` to list and use cameras"
    )))
}

/// Sends one sd_notify datagram if `NOTIFY_SOCKET` is set (a path, or `@name` for an abstract
/// socket); errors are ignored, as systemd's own client does.
pub fn notify(state: &str) {
    if let Some(addr) = std::env::var_os("NOTIFY_SOCKET") {
        let _ = send_notify(&addr.to_string_lossy(), state);
    }
}

fn send_notify(addr: &str, state: &str) -> std::io::Result<()> {
    use std::os::unix::net::UnixDatagram;
    let sock = UnixDatagram::unbound()?;
    if let Some(name) = addr.strip_prefix('@') {
        use std::os::linux::net::SocketAddrExt;
        let a = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())?;
        sock.send_to_addr(state.as_bytes(), &a)?;
    } else {
        sock.send_to(state.as_bytes(), addr)?;
    }
    Ok(())
}

/// systemd notification as an output: READY=1 with the first published cloud (the start-up
/// calibration has finished, and a cloud exists for units ordered after ours), STATUS= and
/// WATCHDOG=1 with each health snapshot (about 1 Hz, so `WatchdogSec=` must be at least 2 s);
/// a pipeline that stops publishing health stops feeding the watchdog.
pub struct Notifier {
    /// `NOTIFY_SOCKET`.
    addr: String,
    ready: bool,
    watchdog: Option<Duration>,
    last_ping: Option<Instant>,
    contact: bool,
}

impl Notifier {
    pub fn from_env() -> Option<Self> {
        let addr = std::env::var_os("NOTIFY_SOCKET")?
            .to_string_lossy()
            .into_owned();
        // WATCHDOG_PID, when set, names the process the watchdog is for.
        let for_us = std::env::var("WATCHDOG_PID")
            .ok()
            .and_then(|p| p.parse::<u32>().ok())
            .is_none_or(|p| p == std::process::id());
        let watchdog = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|u| u.parse::<u64>().ok())
            .filter(|_| for_us)
            .map(|u| Duration::from_micros(u / 2));
        // At once, so that `systemctl status` says what the unit does before the first health
        // snapshot (a second away) or READY=1 (after the start-up calibration).
        let _ = send_notify(&addr, "STATUS=starting: collecting rest frames");
        Some(Self {
            addr,
            ready: false,
            watchdog,
            last_ping: None,
            contact: false,
        })
    }
}

impl Output for Notifier {
    fn publish_cloud(&mut self, cloud: &MarkerCloud) -> Result<(), OutputError> {
        self.contact = cloud.contact;
        if !self.ready {
            self.ready = true;
            let _ = send_notify(&self.addr, "READY=1\nSTATUS=publishing");
        }
        Ok(())
    }

    fn publish_health(&mut self, h: &Health) -> Result<(), OutputError> {
        let mut msg = String::new();
        if let Some(every) = self.watchdog {
            // Health comes about once a second; ping at least every half watchdog period.
            if self
                .last_ping
                .is_none_or(|t| t.elapsed() + HEALTH_SLACK >= every)
            {
                msg.push_str("WATCHDOG=1\n");
                self.last_ping = Some(Instant::now());
            }
        }
        msg.push_str("STATUS=");
        msg.push_str(&health_line(h, self.contact));
        // Like systemd's own client, a notification that cannot be sent is not an error.
        let _ = send_notify(&self.addr, &msg);
        Ok(())
    }
}

/// Health may come this late; a ping is sent early rather than late.
const HEALTH_SLACK: Duration = Duration::from_millis(1100);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::output::{CalibrationSource, CalibrationStatus, Level};
    use std::os::unix::net::UnixDatagram;

    fn health() -> Health {
        Health {
            level: Level::Ok,
            message: "ok".into(),
            source: "sim".into(),
            frame_rate_hz: 30.0,
            latency_p50: Duration::from_millis(1),
            latency_p99: Duration::from_millis(3),
            frames_captured: 10,
            frames_published: 9,
            frames_dropped: 1,
            frames_skipped: 0,
            markers_tracked: 350,
            markers_total: 357,
            calibration: CalibrationStatus {
                source: CalibrationSource::Fresh,
                method: "mbsc".into(),
                residual: 0.0014,
                predicted_error_mm: 0.004,
                created: std::time::SystemTime::now(),
            },
            recalibrating: false,
            log_writes_dropped: 0,
            starting: false,
        }
    }

    fn recv(sock: &UnixDatagram) -> String {
        let mut buf = [0u8; 4096];
        let n = sock.recv(&mut buf).unwrap();
        String::from_utf8_lossy(&buf[..n]).into_owned()
    }

    #[test]
    fn sd_notify_ready_then_status_and_watchdog_on_path_and_abstract_sockets() {
        let dir = std::env::temp_dir().join(format!("gelstereo-notify-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let sock = UnixDatagram::bind(&path).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut n = Notifier {
            addr: path.to_string_lossy().into_owned(),
            ready: false,
            watchdog: Some(Duration::from_millis(500)),
            last_ping: None,
            contact: false,
        };
        // Health during the start-up is a status, not readiness.
        n.publish_health(&health()).unwrap();
        let first = recv(&sock);
        assert!(first.starts_with("WATCHDOG=1\nSTATUS=30.0 fps"), "{first}");
        // READY=1 comes with the first published cloud, once.
        let cloud = MarkerCloud {
            seq: 0,
            capture: std::time::SystemTime::now(),
            points: vec![],
            contact: false,
            stamp: None,
            images: None,
        };
        n.publish_cloud(&cloud).unwrap();
        assert_eq!(recv(&sock), "READY=1\nSTATUS=publishing");
        n.publish_cloud(&cloud).unwrap();
        n.publish_health(&health()).unwrap();
        let second = recv(&sock);
        // A half period below the health interval: every snapshot pings.
        assert!(second.starts_with("WATCHDOG=1\nSTATUS="), "{second}");
        assert!(second.contains("350/357 markers"), "{second}");

        use std::os::linux::net::SocketAddrExt;
        let name = format!("gelstereo-test-{}", std::process::id());
        let a = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let abs = UnixDatagram::bind_addr(&a).unwrap();
        abs.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        send_notify(&format!("@{name}"), "STOPPING=1").unwrap();
        assert_eq!(recv(&abs), "STOPPING=1");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
