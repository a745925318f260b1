//! An event count: a counter that notifiers bump and waiters sleep on until it moves.
//!
//! A waiter reads [`EventCount::current`] *before* it checks its condition and then waits for the
//! count to move past that value, so a change made between its check and its sleep still wakes
//! it (no lost wake-up), and it sleeps instead of polling. Polling is not free on a small
//! machine: an agent that woke every 200 µs during its lockstep wait took 15–20 % of the
//! learner's gradient steps on the same two cores (BENCHMARKS.md, "Session 17: waking up costs
//! the learner").

use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

#[derive(Debug, Default)]
pub struct EventCount {
    count: Mutex<u64>,
    changed: Condvar,
}

impl EventCount {
    /// The count now. Take it before checking the condition that [`EventCount::wait_past`] is
    /// to wait on.
    pub fn current(&self) -> u64 {
        *self.lock()
    }

    /// Something a waiter looks at has changed: bump the count and wake every waiter.
    pub fn notify(&self) {
        *self.lock() += 1;
        self.changed.notify_all();
    }

    /// Sleeps until the count differs from `seen` or `timeout` has passed, whichever is first;
    /// returns the count then.
    pub fn wait_past(&self, seen: u64, timeout: Duration) -> u64 {
        let deadline = Instant::now() + timeout;
        let mut count = self.lock();
        while *count == seen {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            count = match self.changed.wait_timeout(count, deadline - now) {
                Ok((guard, _)) => guard,
                Err(poisoned) => poisoned.into_inner().0,
            };
        }
        *count
    }

    /// A notifier that panicked while holding the lock has still bumped or not bumped the
    /// count; either value is a count.
    fn lock(&self) -> MutexGuard<'_, u64> {
        self.count.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn a_change_before_the_wait_is_not_lost() {
        let ev = EventCount::default();
        let seen = ev.current();
        ev.notify();
        let t0 = Instant::now();
        assert_eq!(ev.wait_past(seen, Duration::from_secs(10)), seen + 1);
        assert!(t0.elapsed() < Duration::from_secs(5), "waited for a change that had happened");
    }

    #[test]
    fn a_waiter_wakes_on_notify_from_another_thread() {
        let ev = Arc::new(EventCount::default());
        let seen = ev.current();
        // The notifier goes once the waiter has taken its count and is about to wait. Whether the
        // notify lands before or during the wait, the wait must end on it, not on the timeout.
        let about_to_wait = Arc::new(std::sync::Barrier::new(2));
        let notifier = {
            let (ev, about_to_wait) = (ev.clone(), about_to_wait.clone());
            std::thread::spawn(move || {
                about_to_wait.wait();
                ev.notify();
            })
        };
        about_to_wait.wait();
        let t0 = Instant::now();
        let now = ev.wait_past(seen, Duration::from_secs(30));
        notifier.join().unwrap();
        assert_eq!(now, seen + 1);
        assert!(t0.elapsed() < Duration::from_secs(15), "woke by the timeout, not the notify");
    }

    #[test]
    fn without_a_change_the_wait_ends_at_the_timeout() {
        let ev = EventCount::default();
        let seen = ev.current();
        let t0 = Instant::now();
        assert_eq!(ev.wait_past(seen, Duration::from_millis(30)), seen);
        assert!(t0.elapsed() >= Duration::from_millis(30));
    }
}
