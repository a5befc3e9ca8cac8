//! A persistent second thread for a stage whose work splits in two halves (a frame's left and
//! right image): the stage's thread hands one half over with [`Helper::start`], does the other
//! itself, and takes the result back with [`Helper::finish`]. No thread is started per frame, and
//! the halves never wait behind other work, as they would in a shared pool that the sources keep
//! busy rendering. Jobs and results are moved, not copied: an image travels as its buffer.

use std::sync::mpsc;
use std::thread::JoinHandle;

/// See the module documentation. The helper's own state (a detector, say) lives in the closure
/// given to [`Helper::spawn`].
pub(super) struct Helper<J, R> {
    name: String,
    /// `None` once dropped, which ends the thread.
    jobs: Option<mpsc::SyncSender<J>>,
    results: mpsc::Receiver<R>,
    thread: Option<JoinHandle<()>>,
}

impl<J: Send + 'static, R: Send + 'static> Helper<J, R> {
    /// Starts the thread `gelstereo-{name}`, which runs `work` on every job it is given.
    pub(super) fn spawn(
        name: &str,
        mut work: impl FnMut(J) -> R + Send + 'static,
    ) -> std::io::Result<Self> {
        let (jobs, job_rx) = mpsc::sync_channel::<J>(1);
        let (result_tx, results) = mpsc::sync_channel::<R>(1);
        let thread = std::thread::Builder::new()
            .name(format!("gelstereo-{name}"))
            .spawn(move || {
                for job in job_rx {
                    if result_tx.send(work(job)).is_err() {
                        break;
                    }
                }
            })?;
        Ok(Self {
            name: name.to_string(),
            jobs: Some(jobs),
            results,
            thread: Some(thread),
        })
    }

    /// Hands a job over; [`finish`](Self::finish) takes its result. One job at a time.
    pub(super) fn start(&self, job: J) {
        // A helper that died is reported by `finish`, where its result is missing.
        if let Some(jobs) = &self.jobs {
            let _ = jobs.send(job);
        }
    }

    /// The result of the job handed over last. A panic in the helper's work is a bug: it
    /// panics here too, which ends the stage like any other panic of its own.
    pub(super) fn finish(&self) -> R {
        self.results
            .recv()
            .unwrap_or_else(|_| panic!("the gelstereo-{} thread died", self.name))
    }
}

impl<J, R> Drop for Helper<J, R> {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jobs_run_on_the_helper_thread_and_a_panic_is_reported() {
        let h = Helper::spawn("test-helper", |x: u32| {
            let name = std::thread::current().name().map(str::to_string);
            (x * 2, name)
        })
        .unwrap();
        for x in 0..100 {
            h.start(x);
            let (y, name) = h.finish();
            assert_eq!(y, 2 * x);
            assert_eq!(name.as_deref(), Some("gelstereo-test-helper"));
        }
        drop(h);
        let bad = Helper::spawn("test-panics", |x: u32| {
            assert!(x < 1, "a bug");
            x
        })
        .unwrap();
        bad.start(5);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| bad.finish()));
        assert!(r.is_err(), "the helper's panic must reach the stage");
    }
}
