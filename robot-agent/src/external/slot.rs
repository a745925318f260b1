//! [`LatestSlot`]: a latest-value cell of `N` 64-bit words that one side writes and another reads
//! without locks or allocation (a sequence lock over atomics).
//!
//! The writer bumps the sequence to odd, stores the words, bumps it to even; a reader retries
//! while the sequence is odd or changed under it. Readers never block a writer. Several writers
//! must be serialised by the caller (the network side holds a mutex; the control thread is the
//! only writer of its target slot).

use std::sync::atomic::{fence, AtomicU64, Ordering};

/// A latest-only cell of `N` words.
#[derive(Debug)]
pub struct LatestSlot<const N: usize> {
    seq: AtomicU64,
    words: [AtomicU64; N],
}

impl<const N: usize> Default for LatestSlot<N> {
    fn default() -> Self {
        Self { seq: AtomicU64::new(0), words: std::array::from_fn(|_| AtomicU64::new(0)) }
    }
}

impl<const N: usize> LatestSlot<N> {
    /// Replaces the value (one writer at a time).
    pub fn write(&self, value: &[u64; N]) {
        let s = self.seq.load(Ordering::Relaxed);
        self.seq.store(s.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        for (w, v) in self.words.iter().zip(value) {
            w.store(*v, Ordering::Relaxed);
        }
        self.seq.store(s.wrapping_add(2), Ordering::Release);
    }

    /// A consistent copy of the latest value and the number of writes so far (0: never written).
    pub fn read(&self) -> ([u64; N], u64) {
        loop {
            let s1 = self.seq.load(Ordering::Acquire);
            if s1 % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let value = std::array::from_fn(|i| self.words[i].load(Ordering::Relaxed));
            fence(Ordering::Acquire);
            if self.seq.load(Ordering::Relaxed) == s1 {
                return (value, s1 / 2);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn reads_are_never_torn() {
        // The writer stores the same number in every word; a torn read would mix two.
        let slot = Arc::new(LatestSlot::<8>::default());
        let w = slot.clone();
        let writer = std::thread::spawn(move || {
            for k in 1..=200_000u64 {
                w.write(&[k; 8]);
            }
        });
        let mut last = 0;
        while last < 200_000 {
            let (v, writes) = slot.read();
            assert!(v.iter().all(|&x| x == v[0]), "torn read {v:?}");
            assert!(v[0] >= last, "went backwards: {} after {last}", v[0]);
            assert_eq!(writes, v[0], "write count and value disagree");
            last = v[0];
        }
        writer.join().unwrap();
    }
}
