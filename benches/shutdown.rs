//! How long `gelstereo run` takes to exit after SIGTERM, in every phase of its life (issue 16:
//! within 2 s, exit 0): reading its configuration, collecting the start-up's rest frames, the
//! start-up self-calibration (Tip; Palm1.0 with shell-deviation terms, a 40 s and longer one),
//! running on the simulator, replaying as fast as possible, publishing on ROS 2 (in a
//! loopback-only network namespace, as root), and, in process, a recalibration.
//!
//! `cargo bench --bench shutdown [-- --runs N]` (default 5 runs a phase): prints the median and
//! the largest time from the signal to the exit, and every exit code.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_gelstereo")
}

/// When to send the signal: after a delay from the start, or a delay after a log line.
enum When {
    After(Duration),
    AfterLine(&'static str, Duration),
}

struct Phase {
    name: &'static str,
    /// The command line; a leading "netns" runs it in a loopback-only network namespace.
    args: Vec<String>,
    when: When,
}

fn spawn(args: &[String], dir: &Path) -> Child {
    let (prog, rest): (String, Vec<String>) = if args.first().map(String::as_str) == Some("netns") {
        let mut v = vec![
            "-n".to_string(),
            "sh".into(),
            "-c".into(),
            "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\"".into(),
            bin().into(),
        ];
        v.extend(args[1..].iter().cloned());
        ("unshare".into(), v)
    } else {
        (bin().into(), args.to_vec())
    };
    Command::new(prog)
        .args(rest)
        .current_dir(dir)
        .env("XDG_STATE_HOME", dir.join("state"))
        .env("RUST_LOG", "info")
        .env_remove("NOTIFY_SOCKET")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn")
}

/// One run: the time from SIGTERM to the exit, and the exit code.
fn once(p: &Phase, dir: &Path) -> (Duration, Option<i32>) {
    let _ = std::fs::remove_dir_all(dir.join("state"));
    let mut child = spawn(&p.args, dir);
    let err = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        for line in BufReader::new(err).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let start = Instant::now();
    match p.when {
        When::After(d) => std::thread::sleep(d),
        When::AfterLine(text, d) => {
            loop {
                match rx.recv_timeout(Duration::from_secs(120)) {
                    Ok(l) if l.contains(text) => break,
                    Ok(_) => {}
                    Err(_) => panic!("{}: no line with {text:?}", p.name),
                }
            }
            std::thread::sleep(d);
        }
    }
    assert!(
        child.try_wait().unwrap().is_none(),
        "{}: ended before the signal ({:?} after the start)",
        p.name,
        start.elapsed()
    );
    let t = Instant::now();
    // `unshare` execs the daemon: the pid is the daemon's either way.
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let took = t.elapsed();
    drop(rx);
    let _ = reader.join();
    (took, status.code())
}

/// A recalibration running in process (the ROS service's command), then the shutdown the signal
/// handler starts: the time from the shutdown to `pipeline::run` returning.
fn recalibrating(dir: &Path) -> (Duration, Option<i32>) {
    use gelstereo::pipeline::config::{DaemonConfig, RawDaemonConfig};
    use gelstereo::pipeline::output::Command as Cmd;
    let mut text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/palm1.toml"))
            .unwrap();
    text.push_str("\n[calibration.shell_deviation]\nbound = 0.1\n");
    std::fs::write(dir.join("palm1-shell.toml"), text).unwrap();
    let raw = RawDaemonConfig::from_toml(
        &format!(
            "sensor = \"{}\"\ncalibration_file = \"{}\"\n[source]\nrest_frames = 3000\n[startup]\ncalibration = \"nominal\"\n[ros]\nenabled = false\n",
            dir.join("palm1-shell.toml").display(),
            dir.join("state/cal.json").display()
        ),
        Path::new("bench.toml"),
    )
    .unwrap();
    let cfg = DaemonConfig::validate(raw, Path::new("bench.toml")).unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let (cmd_tx, cmd_rx) = tokio::sync::mpsc::channel(4);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let stopped_at = std::sync::Arc::new(std::sync::Mutex::new(None::<Instant>));
    let s2 = stopped_at.clone();
    let took = rt.block_on(async move {
        let run = tokio::spawn(gelstereo::pipeline::run(
            cfg,
            Vec::new(),
            cmd_rx,
            async move {
                let _ = stop_rx.await;
                *s2.lock().unwrap() = Some(Instant::now());
            },
        ));
        // Running on nominal values after the start-up; then a recalibration, well under way.
        tokio::time::sleep(Duration::from_secs(3)).await;
        let (reply, _answer) = tokio::sync::oneshot::channel();
        cmd_tx.send(Cmd::Recalibrate { reply }).await.unwrap();
        tokio::time::sleep(Duration::from_secs(4)).await;
        let t = Instant::now();
        let _ = stop_tx.send(());
        let r = run.await.unwrap();
        assert!(r.is_ok(), "{r:?}");
        t.elapsed()
    });
    rt.shutdown_timeout(Duration::from_millis(100));
    (took, Some(0))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let runs = args
        .iter()
        .position(|a| a == "--runs")
        .and_then(|i| args.get(i + 1))
        .and_then(|n| n.parse().ok())
        .unwrap_or(5usize);
    let dir = std::env::temp_dir().join(format!("gelstereo-bench-shutdown-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rec = dir.join("rec");
    let out = Command::new(bin())
        .args([
            "simulate", "--config", "tip", "--scene", "press", "--frames", "60", "--fast",
            "--force", "--out",
        ])
        .arg(&rec)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut palm1 =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/palm1.toml"))
            .unwrap();
    palm1.push_str("\n[calibration.shell_deviation]\nbound = 0.1\n");
    std::fs::write(dir.join("palm1-shell.toml"), palm1).unwrap();
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let rec_s = rec.display().to_string();
    // SAFETY: geteuid has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    let mut phases = vec![
        Phase {
            name: "starting (configuration, outputs)",
            args: s(&["run", "--no-ros"]),
            when: When::After(Duration::from_millis(5)),
        },
        Phase {
            name: "collecting rest frames",
            args: s(&["run", "--no-ros"]),
            when: When::AfterLine("pipeline:", Duration::from_millis(100)),
        },
        Phase {
            name: "start-up MBSC, Tip",
            args: s(&["run", "--no-ros"]),
            when: When::AfterLine("markers at rest", Duration::from_millis(150)),
        },
        Phase {
            name: "start-up MBSC, Palm1.0 with shell deviations",
            args: s(&["run", "--no-ros", "--sensor", "palm1-shell.toml"]),
            when: When::AfterLine("markers at rest", Duration::from_secs(3)),
        },
        Phase {
            name: "running (simulator, 30 fps)",
            args: s(&["run", "--no-ros"]),
            when: When::AfterLine("calibration mbsc (fresh", Duration::from_secs(1)),
        },
        Phase {
            name: "replaying as fast as possible",
            args: s(&[
                "run", "--no-ros", "--source", "replay", "--fast", "--loop", &rec_s,
            ]),
            when: When::AfterLine("calibration mbsc (fresh", Duration::from_secs(1)),
        },
    ];
    if root && Command::new("unshare").arg("--help").output().is_ok() {
        phases.push(Phase {
            name: "running with the ROS 2 node (netns)",
            args: s(&["netns", "run"]),
            when: When::AfterLine("calibration mbsc (fresh", Duration::from_secs(1)),
        });
    }
    println!("SIGTERM to exit, {runs} runs a phase (median, largest; exit codes):");
    let report = |name: &str, mut times: Vec<Duration>, codes: Vec<Option<i32>>| {
        times.sort();
        println!(
            "  {name:<48} {:>6.3} s  {:>6.3} s  {codes:?}",
            times[times.len() / 2].as_secs_f64(),
            times[times.len() - 1].as_secs_f64()
        );
    };
    for p in &phases {
        let (times, codes): (Vec<_>, Vec<_>) = (0..runs).map(|_| once(p, &dir)).unzip();
        report(p.name, times, codes);
    }
    let (times, codes): (Vec<_>, Vec<_>) = (0..runs.min(3)).map(|_| recalibrating(&dir)).unzip();
    report(
        "recalibrating, Palm1.0 with shell deviations (in process)",
        times,
        codes,
    );
    let _ = std::fs::remove_dir_all(&dir);
}
