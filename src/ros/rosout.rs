//! Log records to `/rosout` (rcl_interfaces/Log), so that rqt_console and `ros2 topic echo
//! /rosout` show the daemon's warnings: a `tracing` layer ([`RosoutLayer`]) installed with the
//! logging at start, which forwards records once a node has attached its publisher
//! ([`attach`]): warnings and errors always, info while the start-up runs (until the first
//! cloud, [`startup_done`]), each with the node's logger name. Records are handed to a thread
//! of their own through a bounded queue, so logging never waits on DDS; the DDS stack's own
//! records (`rustdds`, `ros2_client`) are not forwarded.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::Mutex;

use ros2_client::{Log, Publisher};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::layer::Context;
use tracing_subscriber::Layer;

/// Records waiting for the rosout thread; more are dropped (and counted in the next record).
const QUEUE: usize = 256;

struct Sink {
    tx: SyncSender<Log>,
    name: String,
    /// The most verbose level forwarded after the start-up (warn, or as `--log-level` says).
    level: Level,
}

static SINK: Mutex<Option<Sink>> = Mutex::new(None);
static STARTUP_DONE: AtomicBool = AtomicBool::new(false);
/// Records dropped since the last one sent.
static DROPPED: AtomicU64 = AtomicU64::new(0);

/// Sends records to `publisher` from now on, named `name` (the node's logger name). `level` is
/// the most verbose level forwarded after the start-up: warn, unless the log level is higher.
pub fn attach(publisher: Publisher<Log>, name: String, level: Level) -> std::io::Result<()> {
    let (tx, rx) = sync_channel::<Log>(QUEUE);
    std::thread::Builder::new()
        .name("ros-rosout".into())
        .spawn(move || {
            for log in rx {
                let _ = publisher.publish(log);
            }
        })?;
    *SINK.lock().unwrap_or_else(|e| e.into_inner()) = Some(Sink { tx, name, level });
    Ok(())
}

/// Stops forwarding (the node is shutting down); the thread ends with its queue.
pub fn detach() {
    *SINK.lock().unwrap_or_else(|e| e.into_inner()) = None;
}

/// The start-up has finished: info records are no longer forwarded.
pub fn startup_done() {
    STARTUP_DONE.store(true, Ordering::Relaxed);
}

/// The `tracing` layer; see the module documentation.
pub struct RosoutLayer;

struct Message(String);

impl tracing::field::Visit for Message {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        } else {
            self.0.push_str(&format!(" {}={value:?}", field.name()));
        }
    }
    fn record_str(&mut self, field: &tracing::field::Field, value: &str) {
        if field.name() == "message" {
            self.0 = value.to_string();
        } else {
            self.0.push_str(&format!(" {}={value}", field.name()));
        }
    }
}

impl<S: Subscriber> Layer<S> for RosoutLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let meta = event.metadata();
        let target = meta.target();
        if target.starts_with("rustdds") || target.starts_with("ros2_client") {
            return;
        }
        let level = *meta.level();
        let guard = SINK.lock().unwrap_or_else(|e| e.into_inner());
        let Some(sink) = guard.as_ref() else {
            return;
        };
        // tracing orders levels by verbosity: ERROR < WARN < INFO < DEBUG < TRACE.
        let wanted =
            level <= sink.level || (level == Level::INFO && !STARTUP_DONE.load(Ordering::Relaxed));
        if !wanted {
            return;
        }
        let mut msg = Message(String::new());
        event.record(&mut msg);
        let dropped = DROPPED.swap(0, Ordering::Relaxed);
        if dropped > 0 {
            msg.0.push_str(&format!(
                " ({dropped} earlier records not sent: queue full)"
            ));
        }
        let log = Log {
            stamp: ros2_client::builtin_interfaces::Time::now(),
            level: match level {
                Level::ERROR => 40,
                Level::WARN => 30,
                Level::INFO => 20,
                _ => 10,
            },
            name: sink.name.clone(),
            msg: msg.0,
            file: meta.file().unwrap_or_default().to_string(),
            function: target.to_string(),
            line: meta.line().unwrap_or(0),
        };
        match sink.tx.try_send(log) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                DROPPED.fetch_add(dropped + 1, Ordering::Relaxed);
            }
            Err(TrySendError::Disconnected(_)) => {
                drop(guard);
                detach();
            }
        }
    }
}
