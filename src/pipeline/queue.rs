//! A bounded queue between two pipeline threads that drops the OLDEST item when full: under
//! overload the consumer always gets the freshest frame, and latency stays bounded by the queue
//! depth instead of growing.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// What a [`DropQueue::pop`] found.
#[derive(Debug, PartialEq)]
pub enum Pop<T> {
    Item(T),
    /// Nothing arrived within the timeout.
    Empty,
    /// Closed by the producer and drained.
    Closed,
}

#[derive(Debug)]
struct State<T> {
    items: VecDeque<T>,
    closed: bool,
}

/// See the module documentation.
#[derive(Debug)]
pub struct DropQueue<T> {
    state: Mutex<State<T>>,
    ready: Condvar,
    /// Signalled when a pop makes room, for [`DropQueue::push_wait`].
    space: Condvar,
    capacity: usize,
}

impl<T> DropQueue<T> {
    pub fn new(capacity: usize) -> Self {
        Self {
            state: Mutex::new(State {
                items: VecDeque::with_capacity(capacity.max(1)),
                closed: false,
            }),
            ready: Condvar::new(),
            space: Condvar::new(),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<T>> {
        // A panicking holder cannot leave the deque inconsistent, so a poisoned lock is usable.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Adds an item; returns the oldest one if it had to make room.
    pub fn push(&self, item: T) -> Option<T> {
        let mut s = self.lock();
        let dropped = if s.items.len() >= self.capacity {
            s.items.pop_front()
        } else {
            None
        };
        s.items.push_back(item);
        drop(s);
        self.ready.notify_one();
        dropped
    }

    /// Adds an item, waiting for room instead of dropping (for offline sources, which can wait);
    /// gives the item back if `stop` is set or the queue closes while waiting.
    pub fn push_wait(&self, item: T, stop: &std::sync::atomic::AtomicBool) -> Result<(), T> {
        let mut s = self.lock();
        while s.items.len() >= self.capacity {
            if s.closed || stop.load(std::sync::atomic::Ordering::Relaxed) {
                return Err(item);
            }
            // A timeout, so a stop without a pop is seen.
            s = self
                .space
                .wait_timeout(s, Duration::from_millis(20))
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        s.items.push_back(item);
        drop(s);
        self.ready.notify_one();
        Ok(())
    }

    /// Adds an item, waiting for room as long as it takes, for a stage that must not drop what
    /// reached it: gives the item back only if the queue is closed (its consumer has ended).
    pub fn push_until_closed(&self, item: T) -> Result<(), T> {
        let mut s = self.lock();
        while s.items.len() >= self.capacity {
            if s.closed {
                return Err(item);
            }
            s = self.space.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        s.items.push_back(item);
        drop(s);
        self.ready.notify_one();
        Ok(())
    }

    /// Takes the oldest item, waiting up to `timeout`.
    pub fn pop(&self, timeout: Duration) -> Pop<T> {
        let deadline = Instant::now() + timeout;
        let mut s = self.lock();
        loop {
            if let Some(x) = s.items.pop_front() {
                drop(s);
                self.space.notify_one();
                return Pop::Item(x);
            }
            if s.closed {
                return Pop::Closed;
            }
            let now = Instant::now();
            if now >= deadline {
                return Pop::Empty;
            }
            s = self
                .ready
                .wait_timeout(s, deadline - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    /// No more items will come; consumers drain what is left, then see [`Pop::Closed`].
    /// Producers waiting for room get their item back: a consumer closes its input when it ends.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
        self.space.notify_all();
    }

    /// A guard that closes the queue when dropped: a stage holds one for each of its queues, so
    /// that its neighbours stop waiting on it however it ends (a panic included).
    pub fn closer(&self) -> Closer<'_, T> {
        Closer(self)
    }

    pub fn len(&self) -> usize {
        self.lock().items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// See [`DropQueue::closer`].
pub struct Closer<'a, T>(&'a DropQueue<T>);

impl<T> Drop for Closer<'_, T> {
    fn drop(&mut self) {
        self.0.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push_wait_waits_for_room_instead_of_dropping() {
        use std::sync::atomic::AtomicBool;
        use std::sync::Arc;
        let q = Arc::new(DropQueue::new(1));
        let stop = Arc::new(AtomicBool::new(false));
        let (q2, s2) = (q.clone(), stop.clone());
        let producer = std::thread::spawn(move || {
            for i in 0..50 {
                q2.push_wait(i, &s2).unwrap();
            }
        });
        let mut got = Vec::new();
        while got.len() < 50 {
            if let Pop::Item(x) = q.pop(Duration::from_secs(5)) {
                got.push(x);
            }
        }
        producer.join().unwrap();
        assert_eq!(got, (0..50).collect::<Vec<_>>());
        // A full queue and a stop: the item comes back instead of blocking forever.
        q.push(7);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        assert_eq!(q.push_wait(8, &stop), Err(8));
    }

    #[test]
    fn push_until_closed_waits_for_room_until_the_consumer_closes() {
        use std::sync::Arc;
        let q = Arc::new(DropQueue::new(1));
        assert_eq!(q.push_until_closed(1), Ok(()));
        let q2 = q.clone();
        let t = std::thread::spawn(move || q2.push_until_closed(2));
        std::thread::sleep(Duration::from_millis(20));
        assert_eq!(q.pop(Duration::ZERO), Pop::Item(1));
        assert_eq!(t.join().unwrap(), Ok(()));
        let q2 = q.clone();
        let t = std::thread::spawn(move || q2.push_until_closed(3));
        std::thread::sleep(Duration::from_millis(20));
        q.close();
        assert_eq!(t.join().unwrap(), Err(3));
    }

    #[test]
    fn drops_the_oldest_and_drains_after_close() {
        let q = DropQueue::new(2);
        assert_eq!(q.push(1), None);
        assert_eq!(q.push(2), None);
        assert_eq!(q.push(3), Some(1));
        q.close();
        let z = Duration::ZERO;
        assert_eq!(q.pop(z), Pop::Item(2));
        assert_eq!(q.pop(z), Pop::Item(3));
        assert_eq!(q.pop(z), Pop::Closed);
    }

    #[test]
    fn pop_waits_for_a_producer() {
        let q = std::sync::Arc::new(DropQueue::new(1));
        let q2 = q.clone();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            q2.push(7);
        });
        assert_eq!(q.pop(Duration::from_secs(5)), Pop::Item(7));
        assert_eq!(q.pop(Duration::from_millis(1)), Pop::Empty);
        t.join().unwrap();
    }
}
