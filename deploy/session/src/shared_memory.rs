//! Policy pushes through POSIX shared memory to peers on the same host.
//!
//! A policy push is one `PolicyWeights` message of about 270 kB to every agent. Over loopback TCP
//! each agent's link carries its own copy in five fragments, and the links are served one after
//! the other (BENCHMARKS.md, "Fleet": at eight agents the last one had a push 8.6 ms after the
//! learner put it). With shared memory the learner writes the message once into a chunk of its
//! [`SharedMemoryPool`] and every same-host agent receives a descriptor of that chunk; agents on
//! other hosts get the bytes as before (Zenoh converts the chunk for links whose other end cannot
//! map it). Only the learner allocates: Zenoh's *implicit* optimisation (which copies every
//! message over 3 kB into a pool of the sending process) stays off in every config here, so the
//! agents' transition batches go through the socket and no receiver maps more than the
//! learner's one pool.
//!
//! Zenoh maps and locks (`mlock`) every pool it reads from, and a receiver that cannot map a
//! chunk drops the message (logged at debug level only). So shared memory is used only where the
//! process may lock [`MEMLOCK_NEEDED`] bytes ([`memlock_allows_shared_memory`]); otherwise
//! [`crate::ConnectArgs::zenoh_config`] turns it off with a warning that says how to allow it.

use std::sync::atomic::{AtomicU64, Ordering};

use zenoh::bytes::ZBytes;
use zenoh::shm::{Defragment, GarbageCollect, PosixShmProviderBackend, ShmProvider, ShmProviderBuilder};
use zenoh::Wait;

/// The learner's pool, in bytes: 4 MiB, room for fifteen 270 kB pushes not yet released by
/// every receiver.
pub const POLICY_POOL_BYTES: usize = 4 << 20;

/// Bytes a process must be allowed to lock (`ulimit -l`, systemd's `LimitMEMLOCK=`) to use
/// shared memory: the learner's pool plus as much again for Zenoh's own small segments and for a
/// pool that is being replaced. 8 MiB, the Linux default for unprivileged processes.
pub const MEMLOCK_NEEDED: u64 = 2 * POLICY_POOL_BYTES as u64;

/// Why this process may not use shared memory.
#[derive(Debug, thiserror::Error)]
pub enum MemlockError {
    #[error("getrlimit(RLIMIT_MEMLOCK) failed: {0}")]
    Query(std::io::Error),
    #[error(
        "this process may lock {allowed_kib} KiB of memory (ulimit -l), shared memory needs {needed_kib} KiB"
    )]
    TooLow { allowed_kib: u64, needed_kib: u64 },
}

/// `Ok` where this process may lock [`MEMLOCK_NEEDED`] bytes (root, or `RLIMIT_MEMLOCK` at least
/// that), else why not.
pub fn memlock_allows_shared_memory() -> Result<(), MemlockError> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        return Ok(()); // CAP_IPC_LOCK: no limit applies
    }
    let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: `limit` is a valid rlimit for getrlimit to fill.
    if unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut limit) } != 0 {
        return Err(MemlockError::Query(std::io::Error::last_os_error()));
    }
    if limit.rlim_cur == libc::RLIM_INFINITY || limit.rlim_cur >= MEMLOCK_NEEDED {
        Ok(())
    } else {
        Err(MemlockError::TooLow { allowed_kib: limit.rlim_cur / 1024, needed_kib: MEMLOCK_NEEDED / 1024 })
    }
}

/// Whether `config` has `transport/shared_memory/enabled` set (Zenoh's default: yes).
pub fn enabled_in(config: &zenoh::Config) -> bool {
    config.get_json("transport/shared_memory/enabled").map(|v| v.trim() == "true").unwrap_or(true)
}

/// A shared-memory pool that large messages are copied into before they are put, so that
/// same-host subscribers receive a descriptor instead of the bytes. Falls back to plain bytes
/// (counted) when shared memory is off or the pool is full.
pub struct SharedMemoryPool {
    provider: Option<ShmProvider<PosixShmProviderBackend>>,
    in_shared_memory: AtomicU64,
    as_bytes: AtomicU64,
}

impl std::fmt::Debug for SharedMemoryPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SharedMemoryPool")
            .field("active", &self.is_active())
            .field("counts", &self.counts())
            .finish()
    }
}

impl SharedMemoryPool {
    /// A pool that never allocates: every payload goes as plain bytes.
    pub fn disabled() -> Self {
        Self { provider: None, in_shared_memory: AtomicU64::new(0), as_bytes: AtomicU64::new(0) }
    }

    /// A pool of `bytes` bytes where the session `config` has shared memory enabled, else
    /// [`SharedMemoryPool::disabled`]. A pool that cannot be created is logged and disabled.
    pub fn for_config(config: &zenoh::Config, bytes: usize) -> Self {
        if !enabled_in(config) {
            return Self::disabled();
        }
        match ShmProviderBuilder::default_backend(bytes).wait() {
            Ok(provider) => Self { provider: Some(provider), ..Self::disabled() },
            Err(e) => {
                tracing::warn!(error = %e, bytes, "no shared-memory pool; large messages go as bytes");
                Self::disabled()
            }
        }
    }

    /// Whether payloads are put in shared memory.
    pub fn is_active(&self) -> bool {
        self.provider.is_some()
    }

    /// `payload` copied into a chunk of the pool, or `payload` itself (not copied) where there
    /// is no pool or no room.
    pub fn payload(&self, payload: ZBytes) -> ZBytes {
        if let Some(provider) = &self.provider {
            match provider.alloc(payload.len()).with_policy::<Defragment<GarbageCollect>>().wait() {
                Ok(mut chunk) => {
                    chunk.copy_from_slice(&payload.to_bytes());
                    self.in_shared_memory.fetch_add(1, Ordering::Relaxed);
                    return ZBytes::from(chunk);
                }
                Err(e) => {
                    tracing::debug!(error = ?e, len = payload.len(), "shared-memory pool full; put as bytes")
                }
            }
        }
        self.as_bytes.fetch_add(1, Ordering::Relaxed);
        payload
    }

    /// Payloads made so far: (in shared memory, as plain bytes).
    pub fn counts(&self) -> (u64, u64) {
        (self.in_shared_memory.load(Ordering::Relaxed), self.as_bytes.load(Ordering::Relaxed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pool_round_trips_payloads_and_falls_back_when_full() {
        let config = zenoh::Config::default();
        assert!(enabled_in(&config), "Zenoh enables shared memory by default");
        if let Err(why) = memlock_allows_shared_memory() {
            eprintln!("skipped: {why}");
            return;
        }
        let pool = SharedMemoryPool::for_config(&config, 1 << 20);
        assert!(pool.is_active());
        let message: Vec<u8> = (0..300_000u32).map(|i| (i % 251) as u8).collect();
        let first = pool.payload(ZBytes::from(message[..200_000].to_vec()));
        assert_eq!(first.to_bytes().as_ref(), &message[..200_000]);
        // 1 MiB holds five of these; the rest are still held (`kept`), so they go as bytes.
        let kept: Vec<ZBytes> = (0..8).map(|_| pool.payload(ZBytes::from(message.clone()))).collect();
        assert!(kept.iter().all(|p| p.to_bytes().as_ref() == message.as_slice()));
        let (shm, bytes) = pool.counts();
        assert_eq!(shm + bytes, 9);
        assert!(shm >= 3 && bytes >= 1, "in shared memory {shm}, as bytes {bytes}");
        // Released chunks are reused.
        drop(kept);
        drop(first);
        let again = pool.payload(ZBytes::from(message.clone()));
        assert_eq!(pool.counts().0, shm + 1, "a chunk after the others were released");
        assert_eq!(again.to_bytes().as_ref(), message.as_slice());
    }

    #[test]
    fn a_config_with_shared_memory_off_gives_a_disabled_pool() {
        let mut config = zenoh::Config::default();
        config.insert_json5("transport/shared_memory/enabled", "false").unwrap();
        assert!(!enabled_in(&config));
        let pool = SharedMemoryPool::for_config(&config, 1 << 20);
        assert!(!pool.is_active());
        assert_eq!(pool.payload(ZBytes::from(b"abc".to_vec())).to_bytes().as_ref(), b"abc");
        assert_eq!(pool.counts(), (0, 1));
    }
}
