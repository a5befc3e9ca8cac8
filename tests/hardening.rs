//! Issue 16's cases as regressions: the corpus of `tests/data/fuzz/corpus.toml` (every defect the
//! fuzzer reproduced, with the exit code and the message it must now give), frames that are not
//! regular files, a daemon whose log reader goes away, and SIGTERM during a long start-up
//! calibration (exit 0 within 2 s, nothing saved).

mod common;
use common::exec;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir()
        .join(format!("gelstereo-hardening-{}", std::process::id()))
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A three-frame simulated Tip recording in `dir`.
fn recording(dir: &Path) -> PathBuf {
    let rec = dir.join("rec");
    exec::rest_recording(&rec);
    rec
}

/// Sets `dotted.key` (array elements by number) in a TOML document.
fn set_toml(doc: &mut toml::Value, key: &str, v: toml::Value) {
    let parts: Vec<&str> = key.split('.').collect();
    let mut cur = doc;
    for p in &parts[..parts.len() - 1] {
        cur = match cur {
            toml::Value::Table(t) => t
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(Default::default())),
            toml::Value::Array(a) => &mut a[p.parse::<usize>().unwrap()],
            other => panic!("{key}: {other:?} is not a table"),
        };
    }
    let last = parts[parts.len() - 1];
    match cur {
        toml::Value::Table(t) => {
            t.insert(last.to_string(), v);
        }
        toml::Value::Array(a) => a[last.parse::<usize>().unwrap()] = v,
        other => panic!("{key}: {other:?} is not a table"),
    }
}

/// The same for JSON (values given in TOML, converted).
fn set_json(doc: &mut serde_json::Value, key: &str, v: &toml::Value) {
    let v: serde_json::Value = serde_json::to_value(v).unwrap();
    let mut cur = doc;
    let parts: Vec<&str> = key.split('.').collect();
    for p in &parts[..parts.len() - 1] {
        cur = match cur {
            serde_json::Value::Array(a) => &mut a[p.parse::<usize>().unwrap()],
            o => &mut o[*p],
        };
    }
    let last = parts[parts.len() - 1];
    match cur {
        serde_json::Value::Array(a) => a[last.parse::<usize>().unwrap()] = v,
        o => o[last] = v,
    }
}

/// A calibration file of a built-in sensor as `calibrate mbsc` writes it.
fn calibration(sensor: &str) -> serde_json::Value {
    use gelstereo::calibration::CalibrationFile;
    let cfg = gelstereo::config::SensorConfig::builtin(sensor).unwrap();
    let n = cfg.parameterisation.len();
    let mut f = CalibrationFile::new(&cfg.id, "mbsc", cfg.values.clone())
        .with_parameters(&cfg.parameterisation, Some(&vec![1e-3; n]));
    f.residuals.insert("marker_distance_mm".into(), 0.002);
    serde_json::to_value(&f).unwrap()
}

/// Writes a corpus case's file into `dir`; returns its path (and the recording to use, which a
/// case may have damaged).
fn write_case_file(spec: &toml::Table, dir: &Path, rec: &Path) -> (Option<PathBuf>, PathBuf) {
    let sets = || {
        spec.get("set")
            .and_then(|s| s.as_table())
            .cloned()
            .unwrap_or_default()
    };
    if let Some(sensor) = spec.get("sensor").and_then(|s| s.as_str()) {
        let text = std::fs::read_to_string(root().join(format!("config/{sensor}.toml"))).unwrap();
        let mut doc: toml::Value = toml::from_str(&text).unwrap();
        for (k, v) in sets() {
            set_toml(&mut doc, &k, v);
        }
        let p = dir.join("case.toml");
        std::fs::write(&p, toml::to_string(&doc).unwrap()).unwrap();
        return (Some(p), rec.to_path_buf());
    }
    if spec.get("daemon").is_some() {
        let text = std::fs::read_to_string(root().join("config/daemon.toml")).unwrap();
        let mut doc: toml::Value = toml::from_str(&text).unwrap();
        for (k, v) in sets() {
            set_toml(&mut doc, &k, v);
        }
        let p = dir.join("case.toml");
        std::fs::write(&p, toml::to_string(&doc).unwrap()).unwrap();
        return (Some(p), rec.to_path_buf());
    }
    if let Some(sensor) = spec.get("calibration").and_then(|s| s.as_str()) {
        let mut doc = calibration(sensor);
        for (k, v) in sets() {
            set_json(&mut doc, &k, &v);
        }
        let p = dir.join("case.json");
        std::fs::write(&p, serde_json::to_string_pretty(&doc).unwrap()).unwrap();
        return (Some(p), rec.to_path_buf());
    }
    if let Some(text) = spec.get("text").and_then(|s| s.as_str()) {
        let p = dir.join("case");
        std::fs::write(&p, text).unwrap();
        return (Some(p), rec.to_path_buf());
    }
    if let Some(n) = spec.get("long_line").and_then(|s| s.as_integer()) {
        let p = dir.join("case");
        std::fs::write(&p, format!("ul,vl,ur,vr\n{}", "7".repeat(n as usize))).unwrap();
        return (Some(p), rec.to_path_buf());
    }
    if let Some(target) = spec.get("link").and_then(|s| s.as_str()) {
        // A recording whose manifest.json is a link to `target`.
        let bad = dir.join("linked-rec");
        std::fs::create_dir_all(&bad).unwrap();
        std::os::unix::fs::symlink(target, bad.join("manifest.json")).unwrap();
        std::os::unix::fs::symlink(rec.join("frames"), bad.join("frames")).unwrap();
        return (None, bad);
    }
    panic!("unknown case file {spec:?}");
}

#[test]
fn issue_16_regressions() {
    let text = std::fs::read_to_string(root().join("tests/data/fuzz/corpus.toml")).unwrap();
    let corpus: toml::Table = toml::from_str(&text).unwrap();
    let cases = corpus["case"].as_array().unwrap();
    assert!(cases.len() >= 40, "{} cases", cases.len());
    let base = scratch("corpus");
    let rec = recording(&base);
    let mut failures = Vec::new();
    for (i, case) in cases.iter().enumerate() {
        let case = case.as_table().unwrap();
        let what = case["what"].as_str().unwrap();
        let dir = base.join(format!("case-{i}"));
        std::fs::create_dir_all(&dir).unwrap();
        let (file, rec) = match case.get("file").and_then(|f| f.as_table()) {
            Some(spec) => write_case_file(spec, &dir, &rec),
            None => (None, rec.clone()),
        };
        let args: Vec<String> = case["args"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| {
                let a = a
                    .as_str()
                    .unwrap()
                    .replace("{rec}", &rec.display().to_string());
                match &file {
                    Some(f) => a.replace("{file}", &f.display().to_string()),
                    None => a,
                }
            })
            .collect();
        let argv: Vec<&str> = args.iter().map(String::as_str).collect();
        let ran = exec::run(
            &argv,
            &dir,
            Some(Duration::from_secs(8)),
            Duration::from_secs(12),
        );
        let want = case["exit"].as_integer().unwrap() as i32;
        let mut wrong = Vec::new();
        if ran.code != Some(want) {
            wrong.push(format!("exit {:?}, expected {want}", ran.code));
        }
        for s in case["stderr"].as_array().unwrap() {
            let s = s.as_str().unwrap();
            if !ran.stderr.contains(s) {
                wrong.push(format!("stderr lacks {s:?}"));
            }
        }
        if ran.wall > Duration::from_secs(10) || ran.max_rss > 1 << 30 || ran.crashed() {
            wrong.push("over 10 s or 1 GB, or crashed".into());
        }
        if !wrong.is_empty() {
            failures.push(format!(
                "case {i} ({what}): gelstereo {}: {}\n    {}",
                args.join(" "),
                wrong.join("; "),
                ran.describe()
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn frames_that_are_not_regular_files_are_named() {
    let base = scratch("frames");
    let rec = recording(&base);
    let frame = rec.join("frames/000001_left.png");
    let make_fifo = |p: &Path| {
        let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo on a NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    };
    type Make<'a> = &'a dyn Fn(&Path);
    let kinds: [(&str, Make, &str); 4] = [
        (
            "a symlink loop",
            &|p| std::os::unix::fs::symlink(p, p).unwrap(),
            "cannot read:",
        ),
        (
            "a directory",
            &|p| std::fs::create_dir(p).unwrap(),
            "is a directory, not a regular file",
        ),
        (
            "a dangling link",
            &|p| std::os::unix::fs::symlink("/nonexistent/frame.png", p).unwrap(),
            "is a symbolic link to /nonexistent/frame.png, which does not exist",
        ),
        (
            "a FIFO",
            &make_fifo,
            "is a FIFO (named pipe), not a regular file",
        ),
    ];
    let saved = base.join("saved.png");
    std::fs::rename(&frame, &saved).unwrap();
    for (what, make, says) in kinds {
        make(&frame);
        let ran = exec::run(
            &["detect", rec.to_str().unwrap()],
            &base,
            None,
            Duration::from_secs(10),
        );
        assert_eq!(ran.code, Some(2), "{what}: {}", ran.describe());
        assert!(
            ran.stderr.contains("frame 1")
                && ran.stderr.contains(says)
                && !ran.stderr.contains("missing"),
            "{what}: {}",
            ran.stderr
        );
        if frame.is_dir() {
            std::fs::remove_dir(&frame).unwrap();
        } else {
            std::fs::remove_file(&frame).unwrap();
        }
    }
    std::fs::rename(&saved, &frame).unwrap();
}

#[test]
fn csv_from_standard_input_and_from_a_pipe_still_work() {
    // Special files are refused, but `-` and a FIFO (`<(...)`) are streams the CSV tools read.
    let dir = scratch("streams");
    let project = Command::new(exec::bin())
        .args(["project", "--config", "tip", "-"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    {
        use std::io::Write;
        let mut stdin = project.stdin.as_ref().unwrap();
        stdin.write_all(b"x,y,z\n4.0,0.5,27.0\n").unwrap();
    }
    let mut project = project;
    drop(project.stdin.take());
    let out = project.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let pixels: Vec<f64> = text
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(pixels.len(), 4, "{text}");

    let fifo = dir.join("pixels.fifo");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: mkfifo on a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let writer = {
        let (fifo, text) = (fifo.clone(), text.clone());
        std::thread::spawn(move || std::fs::write(fifo, text).unwrap())
    };
    let out = Command::new(exec::bin())
        .args(["reconstruct", "--config", "tip"])
        .arg(&fifo)
        .output()
        .unwrap();
    writer.join().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let xyz: Vec<f64> = text
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .take(3)
        .map(|v| v.parse().unwrap())
        .collect();
    for (got, want) in xyz.iter().zip([4.0, 0.5, 27.0]) {
        assert!((got - want).abs() < 1e-5, "{text}");
    }
}

/// Spawns the daemon with its standard error piped (and its standard output, when `stdout`);
/// returns the child and a reader of its lines.
fn daemon(
    args: &[&str],
    dir: &Path,
    stdout: bool,
) -> (std::process::Child, BufReader<std::process::ChildStderr>) {
    let mut child = Command::new(exec::bin())
        .args(args)
        .current_dir(dir)
        .env("XDG_STATE_HOME", dir.join("state"))
        .env_remove("NOTIFY_SOCKET")
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(if stdout {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let err = BufReader::new(child.stderr.take().unwrap());
    (child, err)
}

/// Waits for a line containing `text` (at most `within`); the lines read so far.
fn wait_for(
    err: &mut BufReader<std::process::ChildStderr>,
    text: &str,
    within: Duration,
) -> String {
    let start = Instant::now();
    let mut seen = String::new();
    let mut line = String::new();
    while start.elapsed() < within {
        line.clear();
        if err.read_line(&mut line).unwrap_or(0) == 0 {
            break;
        }
        seen.push_str(&line);
        if line.contains(text) {
            return seen;
        }
    }
    panic!("no line with {text:?} within {within:?}:\n{seen}");
}

/// Held by the tests that time a daemon's exit after SIGTERM, so that none of them is timed while
/// another loads the machine (the long start-up calibration takes both cores).
static TIMED: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn timed() -> std::sync::MutexGuard<'static, ()> {
    TIMED.lock().unwrap_or_else(|e| e.into_inner())
}

/// SIGTERM, then the exit status and how long it took.
fn terminate(child: &mut std::process::Child) -> (std::process::ExitStatus, Duration) {
    let t = Instant::now();
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return (s, t.elapsed());
        }
        if t.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn the_daemon_survives_a_closed_log() {
    let _timed = timed();
    // `gelstereo run --no-ros 2>&1 | head -2` exited 101 ("failed printing to stderr").
    let dir = scratch("closed-log");
    let (mut child, mut err) = daemon(&["run", "--no-ros"], &dir, true);
    wait_for(&mut err, "pipeline:", Duration::from_secs(20));
    // Both ends closed, as `2>&1 | head -2` closes them.
    drop(child.stdout.take());
    drop(err);
    // Health lines, the start-up and clouds keep coming with nobody reading.
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        child.try_wait().unwrap().is_none(),
        "the daemon stopped when its log closed"
    );
    let (status, took) = terminate(&mut child);
    assert_eq!(status.code(), Some(0), "{status:?}");
    assert!(took < Duration::from_secs(2), "{took:?}");
}

/// Whether the main thread of `pid` holds (blocks) SIGTERM, and whether it has a handler for it,
/// from its `/proc` status.
fn sigterm_state(pid: u32) -> (bool, bool) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let has = |field: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(field))
            .and_then(|m| u64::from_str_radix(m.trim(), 16).ok())
            .is_some_and(|m| m & (1 << (libc::SIGTERM - 1)) != 0)
    };
    (has("SigBlk:"), has("SigCgt:"))
}

#[test]
fn sigterm_in_the_first_moments_is_a_drain_and_exit_0() {
    let _timed = timed();
    // Before the signal handlers are in place (parsing the arguments, starting the runtime) a
    // SIGTERM is held, then handled: exit 0, not a death by the signal. The window is a few
    // milliseconds: a run that finds the handler already there is signalled too, and at least
    // 3 runs must have been signalled inside the window (on a loaded machine the poll misses it
    // more often: 2 of 40 once, so up to 150 runs are tried; a quiet one needs 3 to 10).
    let dir = scratch("first-moments");
    let mut held = 0;
    for run in 0..150 {
        let (mut child, _err) = daemon(&["run", "--no-ros"], &dir, false);
        let t = Instant::now();
        loop {
            match sigterm_state(child.id()) {
                (true, false) => {
                    held += 1;
                    break;
                }
                (_, true) => break,
                _ => {}
            }
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "run {run}: neither held nor handled SIGTERM"
            );
        }
        let (status, took) = terminate(&mut child);
        assert_eq!(status.code(), Some(0), "run {run}: {status:?}");
        assert!(took < Duration::from_secs(2), "run {run}: {took:?}");
        if held == 3 {
            eprintln!("{} runs, 3 signalled while SIGTERM was held", run + 1);
            return;
        }
    }
    panic!("only {held} of 150 runs were signalled while SIGTERM was held");
}

#[test]
fn sigterm_during_a_long_start_up_calibration_exits_0_within_2_s_and_saves_nothing() {
    let _timed = timed();
    // Palm1.0 with shell-deviation terms: a start-up MBSC of 40 s and more.
    let dir = scratch("long-startup");
    let mut text = std::fs::read_to_string(root().join("config/palm1.toml")).unwrap();
    text.push_str("\n[calibration.shell_deviation]\nbound = 0.1\n");
    std::fs::write(dir.join("palm1-shell.toml"), text).unwrap();
    let (mut child, mut err) = daemon(
        &["run", "--no-ros", "--sensor", "palm1-shell.toml"],
        &dir,
        false,
    );
    wait_for(&mut err, "markers at rest", Duration::from_secs(60));
    // Well into the calibration (its global search, then the polishes).
    std::thread::sleep(Duration::from_secs(3));
    let (status, took) = terminate(&mut child);
    let mut rest = String::new();
    let _ = std::io::Read::read_to_string(&mut err, &mut rest);
    assert_eq!(status.code(), Some(0), "{status:?}\n{rest}");
    assert!(
        took < Duration::from_secs(2),
        "exit {took:?} after SIGTERM\n{rest}"
    );
    assert!(
        rest.contains("cancelled by shutdown: nothing saved, nothing published"),
        "{rest}"
    );
    // The frames queued behind the cancelled calibration are not published on nominal values.
    assert!(rest.contains(" captured, 0 published"), "{rest}");
    assert!(!dir.join("state/gelstereo/palm1-sim-0001.json").exists());
}
