//! Runs the `gelstereo` binary as a user or systemd would, and measures what the hardening
//! targets are about: the exit code or the signal that ended it, the wall time, the peak resident
//! memory (`ru_maxrss` of the child, from `wait4`), and how long it took to go after a SIGTERM.
#![allow(dead_code)]

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// How a run ended.
#[derive(Debug)]
pub struct Ran {
    /// The exit code, `None` when a signal ended it (`signal` says which).
    pub code: Option<i32>,
    pub signal: Option<i32>,
    pub wall: Duration,
    /// Peak resident memory, bytes.
    pub max_rss: u64,
    /// From our SIGTERM to the exit, when one was sent.
    pub after_term: Option<Duration>,
    /// Killed by us at the deadline.
    pub timed_out: bool,
    /// The end of standard error (at most 64 kB).
    pub stderr: String,
}

impl Ran {
    /// A panic (101) or a death by signal other than ours: the things that must never happen.
    pub fn crashed(&self) -> bool {
        self.code == Some(101) || (self.signal.is_some() && !self.timed_out)
    }

    pub fn describe(&self) -> String {
        format!(
            "exit {:?} signal {:?} in {:.2} s, {:.0} MB{}{}: {}",
            self.code,
            self.signal,
            self.wall.as_secs_f64(),
            self.max_rss as f64 / 1e6,
            self.after_term
                .map(|d| format!(", {:.2} s after SIGTERM", d.as_secs_f64()))
                .unwrap_or_default(),
            if self.timed_out { ", TIMED OUT" } else { "" },
            self.stderr
                .lines()
                .rev()
                .take(6)
                .collect::<Vec<_>>()
                .into_iter()
                .rev()
                .collect::<Vec<_>>()
                .join(" | ")
        )
    }
}

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_gelstereo")
}

/// Runs `gelstereo args...` in `dir`; sends SIGTERM after `term_after` if it is still running
/// then; kills it at `deadline`. Address space is capped at 8 GB so that a runaway allocation
/// fails in the child instead of taking the machine.
pub fn run(args: &[&str], dir: &Path, term_after: Option<Duration>, deadline: Duration) -> Ran {
    run_with(args, dir, term_after, deadline, |_| {})
}

pub fn run_with(
    args: &[&str],
    dir: &Path,
    term_after: Option<Duration>,
    deadline: Duration,
    configure: impl FnOnce(&mut Command),
) -> Ran {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(bin());
    cmd.args(args)
        .current_dir(dir)
        .env_remove("NOTIFY_SOCKET")
        .env("RUST_LOG", "warn")
        .env("XDG_STATE_HOME", dir.join("state"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    configure(&mut cmd);
    // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: 8 << 30,
                rlim_max: 8 << 30,
            };
            libc::setrlimit(libc::RLIMIT_AS, &lim);
            Ok(())
        });
    }
    let start = Instant::now();
    let mut child = cmd.spawn().expect("spawn gelstereo");
    let pid = child.id() as libc::pid_t;
    let mut err = child.stderr.take().expect("stderr");
    let reader = std::thread::spawn(move || {
        // Keep the tail: a verbose run must not fill our memory either.
        let mut tail: Vec<u8> = Vec::new();
        let mut buf = [0u8; 8192];
        while let Ok(n) = err.read(&mut buf) {
            if n == 0 {
                break;
            }
            tail.extend_from_slice(&buf[..n]);
            if tail.len() > 128 << 10 {
                tail.drain(..tail.len() - (64 << 10));
            }
        }
        String::from_utf8_lossy(&tail).into_owned()
    });
    let mut termed = None;
    let mut timed_out = false;
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value to be written into.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    loop {
        // SAFETY: waiting for our own child, with valid out-pointers.
        let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
        if r == pid {
            break;
        }
        assert!(r == 0, "wait4: {}", std::io::Error::last_os_error());
        let t = start.elapsed();
        if termed.is_none() && term_after.is_some_and(|a| t >= a) {
            // SAFETY: signalling our own child.
            unsafe { libc::kill(pid, libc::SIGTERM) };
            termed = Some(Instant::now());
        }
        if t >= deadline && !timed_out {
            // SAFETY: as above.
            unsafe { libc::kill(pid, libc::SIGKILL) };
            timed_out = true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let ended = Instant::now();
    let wall = ended - start;
    let stderr = reader.join().unwrap_or_default();
    drop(child); // reaped by wait4 above
    let (code, signal) = if libc::WIFEXITED(status) {
        (Some(libc::WEXITSTATUS(status)), None)
    } else {
        (None, Some(libc::WTERMSIG(status)))
    };
    Ran {
        code,
        signal,
        wall,
        max_rss: usage.ru_maxrss as u64 * 1024,
        after_term: termed.map(|t| ended - t),
        timed_out,
        stderr,
    }
}

/// A three-frame simulated Tip recording (rest) at `dir`, made by the binary.
pub fn rest_recording(dir: &Path) {
    let out = Command::new(bin())
        .args([
            "simulate", "--config", "tip", "--scene", "rest", "--frames", "3",
        ])
        .args(["--fast", "--force", "--out"])
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
