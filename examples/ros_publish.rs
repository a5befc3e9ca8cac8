//! Publishes a simulated recording's ground truth through `ros::RosNode` (and optionally an
//! MCAP file), laid out as `gelstereo run` publishes reconstructions: a publisher of exact
//! values for checking a subscriber, and a way to see the message layout in RViz or Foxglove.
//! It loops over the recording until stopped.
//!
//! ```text
//! ros_publish <recording> [--rate HZ] [--duration S] [--record FILE.mcap] [--lose N] [--ros-args ...]
//! ```
//!
//! Every frame's truth becomes a `MarkerCloud` stamped now (markers seen by only one camera are
//! lost; displacements are from the reference, frame 0 until `~/reset_reference`), looped at
//! `--rate` (default: the recording's frame rate); `--lose N` also reports, in frame `f`, the
//! markers with `id % N == f % N` lost, as a detector that misses some would; a `Health` snapshot with the real counters goes
//! out every second. `~/recalibrate` is refused while the truth has an indenter on the gel (as the
//! daemon refuses in contact) and otherwise answered with the truth's residual, zero.
//! SIGINT/SIGTERM or `--duration` stop it and close the MCAP file. Bad arguments exit with 2.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant, SystemTime};

use gelstereo::geometry::Vec3;
use gelstereo::pipeline::config::DaemonConfig;
use gelstereo::pipeline::output::{
    CalibrationSource, CalibrationStatus, Command, CommandReply, Health, Level, MarkerCloud,
    MarkerPoint, Output,
};
use gelstereo::recording::Recording;
use gelstereo::ros::{McapRecorder, NodeNames, RosArgs, RosNode};
use tokio::signal::unix::{signal, SignalKind};
use tokio::sync::mpsc;

struct Args {
    recording: PathBuf,
    rate: Option<f64>,
    duration: Option<f64>,
    record: Option<PathBuf>,
    lose: Option<u32>,
    ros: RosArgs,
}

const USAGE: &str = "usage: ros_publish <recording> [--rate HZ] [--duration S] [--record FILE.mcap] [--lose N] [--ros-args ...]";

fn parse(argv: &[String]) -> Result<Args, String> {
    let ros = RosArgs::parse(argv).map_err(|e| e.to_string())?;
    let mut recording = None;
    let (mut rate, mut duration, mut record, mut lose) = (None, None, None, None);
    let mut it = argv.iter();
    let number = |flag: &str, v: Option<&String>| -> Result<f64, String> {
        let v = v.ok_or(format!("{flag}: missing value"))?;
        match v.parse::<f64>() {
            Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
            _ => Err(format!("{flag} {v:?}: expected a positive number")),
        }
    };
    while let Some(a) = it.next() {
        match a.as_str() {
            "--ros-args" => break, // the rest is RosArgs'
            "--rate" => rate = Some(number("--rate", it.next())?),
            "--duration" => duration = Some(number("--duration", it.next())?),
            "--lose" => {
                let n = number("--lose", it.next())?;
                if n.fract() != 0.0 || n < 2.0 || n > u32::MAX as f64 {
                    return Err(format!("--lose {n}: expected an integer of at least 2"));
                }
                lose = Some(n as u32);
            }
            "--record" => record = Some(PathBuf::from(it.next().ok_or("--record: missing file")?)),
            s if s.starts_with('-') => return Err(format!("unknown option {s:?}")),
            s if recording.is_none() => recording = Some(PathBuf::from(s)),
            s => return Err(format!("unexpected argument {s:?}")),
        }
    }
    Ok(Args {
        recording: recording.ok_or(USAGE)?,
        rate,
        duration,
        record,
        lose,
        ros,
    })
}

/// One frame of truth: id, position (mm) if both cameras see the marker; and whether an indenter
/// touches the gel.
struct TruthFrame {
    markers: Vec<(u32, Option<Vec3>)>,
    contact: bool,
}

fn load(rec: &Recording) -> Result<Vec<TruthFrame>, String> {
    let mut frames = Vec::with_capacity(rec.len());
    for i in 0..rec.len() {
        let t = rec
            .truth(i)
            .map_err(|e| e.to_string())?
            .ok_or_else(|| format!("{}: frame {i} has no truth file", rec.dir().display()))?;
        let mut markers: Vec<_> = t
            .markers
            .iter()
            .map(|m| {
                (
                    m.id,
                    (m.left.is_some() && m.right.is_some()).then_some(m.position),
                )
            })
            .collect();
        markers.sort_by_key(|m| m.0);
        frames.push(TruthFrame {
            markers,
            contact: t.indenters.iter().any(|d| d.depth_mm > 0.0),
        });
    }
    if frames.iter().all(|f| f.markers.is_empty()) {
        return Err(format!("{}: the truth has no markers", rec.dir().display()));
    }
    Ok(frames)
}

fn cloud(
    seq: u64,
    frame: &TruthFrame,
    reference: &[(u32, Option<Vec3>)],
    lose: Option<u32>,
) -> MarkerCloud {
    let points = frame
        .markers
        .iter()
        .map(|&(id, position)| {
            let position =
                position.filter(|_| lose.is_none_or(|n| u64::from(id % n) != seq % u64::from(n)));
            let rest = reference.iter().find(|r| r.0 == id).and_then(|r| r.1);
            let displacement = match (position, rest) {
                (Some(p), Some(r)) => Some(p - r),
                (Some(_), None) => Some(Vec3::zeros()),
                _ => None,
            };
            MarkerPoint {
                id,
                position,
                displacement,
                gap: if position.is_some() { 0.0 } else { f64::NAN },
            }
        })
        .collect();
    MarkerCloud {
        seq,
        capture: SystemTime::now(),
        points,
        contact: frame.contact,
        stamp: None,
        images: None,
    }
}

fn percentile(sorted: &[Duration], q: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn main() -> ExitCode {
    // The daemon's default filter and colour rule.
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| gelstereo::cli::DEFAULT_LOG_FILTER.into()),
        )
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(std::io::stderr)
        .init();
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let options = argv.iter().take_while(|a| *a != "--ros-args");
    if options.into_iter().any(|a| a == "--help" || a == "-h") {
        println!("{USAGE}\n\nPublishes a recording's ground truth as `gelstereo run` publishes clouds (examples/ros_publish.rs says more).");
        return ExitCode::SUCCESS;
    }
    let args = match parse(&argv) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("ros_publish: {e}");
            return ExitCode::from(2);
        }
    };
    let rec = match Recording::open(&args.recording) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("ros_publish: {e}");
            return ExitCode::from(2);
        }
    };
    let frames = match load(&rec) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("ros_publish: {e}");
            return ExitCode::from(2);
        }
    };
    let rate = args.rate.unwrap_or(rec.frame_rate());
    let rig = rec.config_ref().rig;
    // The daemon's defaults for the recording's sensor (the node's parameters describe it).
    let daemon = DaemonConfig {
        sensor: rec.config(),
        ..DaemonConfig::embedded()
    };
    let cfg = daemon.ros.clone();
    let (tx, rx) = mpsc::channel(8);
    let mut outputs: Vec<Box<dyn Output>> = Vec::new();
    match RosNode::new(&daemon, &args.ros, tx) {
        Ok(node) => outputs.push(Box::new(node)),
        Err(e) => {
            eprintln!("ros_publish: {e}");
            return ExitCode::from(2);
        }
    }
    if let Some(path) = &args.record {
        let names = NodeNames::resolve(&cfg, &args.ros).expect("checked by RosNode::new");
        let topics = names.topics(&args.ros).expect("checked by RosNode::new");
        match McapRecorder::create(path, &cfg, &names, &topics, &rig) {
            Ok(r) => outputs.push(Box::new(r)),
            Err(e) => {
                eprintln!("ros_publish: {e}");
                return ExitCode::from(1);
            }
        }
    }
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("ros_publish: {e}");
            return ExitCode::from(1);
        }
    };
    let code = rt.block_on(publish(
        &mut outputs,
        &frames,
        rate,
        args.duration,
        args.lose,
        rx,
    ));
    for o in &mut outputs {
        if let Err(e) = o.finish() {
            eprintln!("ros_publish: {e}");
            return ExitCode::from(1);
        }
    }
    code
}

async fn publish(
    outputs: &mut [Box<dyn Output>],
    frames: &[TruthFrame],
    rate: f64,
    duration: Option<f64>,
    lose: Option<u32>,
    mut commands: mpsc::Receiver<Command>,
) -> ExitCode {
    let (Ok(mut term), Ok(mut int)) = (
        signal(SignalKind::terminate()),
        signal(SignalKind::interrupt()),
    ) else {
        eprintln!("ros_publish: cannot install signal handlers");
        return ExitCode::from(1);
    };
    let start = Instant::now();
    let started = SystemTime::now();
    let mut reference = frames[0].markers.clone();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
    let mut health_tick = tokio::time::interval(Duration::from_secs(1));
    let mut latencies = Vec::new();
    let (mut seq, mut published, mut last_published, mut last_health) = (0u64, 0u64, 0u64, start);
    let mut tracked = 0;
    loop {
        if duration.is_some_and(|d| start.elapsed().as_secs_f64() >= d) {
            return ExitCode::SUCCESS;
        }
        tokio::select! {
            _ = term.recv() => return ExitCode::SUCCESS,
            _ = int.recv() => return ExitCode::SUCCESS,
            _ = tick.tick() => {
                let frame = &frames[seq as usize % frames.len()];
                let c = cloud(seq, frame, &reference, lose);
                for o in outputs.iter_mut() {
                    if let Err(e) = o.publish_cloud(&c) {
                        eprintln!("ros_publish: {e}");
                        return ExitCode::from(1);
                    }
                }
                latencies.push(c.capture.elapsed().unwrap_or_default());
                tracked = c.tracked();
                seq += 1;
                published += 1;
            }
            _ = health_tick.tick() => {
                latencies.sort();
                let interval = last_health.elapsed().as_secs_f64().max(1e-3);
                let h = Health {
                    level: Level::Ok,
                    message: "ok (ros_publish example: ground truth)".into(),
                    source: "ros_publish truth".into(),
                    frame_rate_hz: (published - last_published) as f64 / interval,
                    latency_p50: percentile(&latencies, 0.5),
                    latency_p99: percentile(&latencies, 0.99),
                    frames_captured: seq,
                    frames_published: published,
                    frames_dropped: 0,
                    frames_skipped: 0,
                    markers_tracked: tracked,
                    markers_total: frames[0].markers.len(),
                    calibration: CalibrationStatus {
                        source: CalibrationSource::Fresh,
                        method: "truth".into(),
                        residual: 0.0,
                        predicted_error_mm: f64::NAN,
                        created: started,
                    },
                    recalibrating: false,
                    log_writes_dropped: 0,
                    starting: false,
                };
                latencies.clear();
                (last_published, last_health) = (published, Instant::now());
                for o in outputs.iter_mut() {
                    if let Err(e) = o.publish_health(&h) {
                        eprintln!("ros_publish: {e}");
                        return ExitCode::from(1);
                    }
                }
            }
            Some(cmd) = commands.recv() => {
                let current = &frames[seq.saturating_sub(1) as usize % frames.len()];
                match cmd {
                    Command::Recalibrate { reply } => {
                        let r = if current.contact {
                            CommandReply { success: false, message: "refused: the gel is in contact".into() }
                        } else {
                            CommandReply { success: true, message: "recalibrated from ground truth: residual 0.000 mm".into() }
                        };
                        let _ = reply.send(r);
                    }
                    Command::ResetReference { reply } => {
                        reference = current.markers.clone();
                        let _ = reply.send(CommandReply {
                            success: true,
                            message: format!("reference taken at frame {}", seq.saturating_sub(1)),
                        });
                    }
                }
            }
        }
    }
}
