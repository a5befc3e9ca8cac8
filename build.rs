//! Puts the git commit the binary is built from into `GELSTEREO_COMMIT` (for `--version`);
//! "unknown" outside a git checkout (a source tarball).

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
}

fn main() {
    let commit = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=GELSTEREO_COMMIT={commit}");
    // Rebuilt when HEAD moves: HEAD itself (a checkout) and the branch it points at (a commit),
    // loose or packed. Only paths that exist: cargo reruns a build script on every build while a
    // watched path is missing, and rebuilds the crate with it (minutes with LTO). A packed branch
    // is watched through its folder, where the next commit writes it loose.
    let path = |p: &str| git(&["rev-parse", "--git-path", p]).map(std::path::PathBuf::from);
    let branch = git(&["symbolic-ref", "-q", "HEAD"]).and_then(|r| path(&r));
    let branch = match branch {
        Some(b) if !b.exists() => b.parent().map(|p| p.to_path_buf()),
        b => b,
    };
    let watched = [path("HEAD"), path("packed-refs"), branch];
    for p in watched.into_iter().flatten().filter(|p| p.exists()) {
        println!("cargo:rerun-if-changed={}", p.display());
    }
    println!("cargo:rerun-if-changed=build.rs");
}
