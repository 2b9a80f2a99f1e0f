//! The coordinator's clock: milliseconds since it started, from which lease deadlines
//! are computed. The real one reads a monotonic `Instant`; a manual one moves only when
//! told, so that tests of lease expiry advance time instead of sleeping through it.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A cheap-to-clone source of "now" in milliseconds.
#[derive(Debug, Clone)]
pub struct Clock(Source);

#[derive(Debug, Clone)]
enum Source {
    Monotonic(Instant),
    Manual(Arc<AtomicU64>),
}

impl Clock {
    /// The real clock, starting at 0 now.
    pub fn monotonic() -> Clock {
        Clock(Source::Monotonic(Instant::now()))
    }

    /// A clock at 0 that only [`Clock::advance`] moves; its clones share the time.
    pub fn manual() -> Clock {
        Clock(Source::Manual(Arc::new(AtomicU64::new(0))))
    }

    /// Milliseconds since the clock started.
    pub fn now_ms(&self) -> u64 {
        match &self.0 {
            Source::Monotonic(start) => start.elapsed().as_millis() as u64,
            Source::Manual(now) => now.load(Ordering::SeqCst),
        }
    }

    /// Moves a manual clock forward by `by`.
    ///
    /// # Panics
    /// On the monotonic clock, which cannot be moved.
    pub fn advance(&self, by: Duration) {
        match &self.0 {
            Source::Monotonic(_) => panic!("the monotonic clock cannot be advanced"),
            Source::Manual(now) => {
                now.fetch_add(by.as_millis() as u64, Ordering::SeqCst);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_manual_clock_moves_only_when_advanced_and_its_clones_share_it() {
        let clock = Clock::manual();
        let clone = clock.clone();
        assert_eq!(clock.now_ms(), 0);
        std::thread::sleep(Duration::from_millis(2));
        assert_eq!(clock.now_ms(), 0);
        clone.advance(Duration::from_millis(1500));
        assert_eq!(clock.now_ms(), 1500);
    }

    #[test]
    fn the_monotonic_clock_does_not_go_back() {
        let clock = Clock::monotonic();
        let a = clock.now_ms();
        assert!(clock.now_ms() >= a);
    }
}
