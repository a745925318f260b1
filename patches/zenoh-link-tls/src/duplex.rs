//
// EU-KGRL patch (not part of the upstream crate): a stream that one reader
// task and one writer task may use at the same time.
//
// Upstream 1.10.2 keeps the `TlsStream` in an `UnsafeCell` and hands out
// `&mut` to the reader and the writer concurrently. A rustls connection is
// one state machine for both directions (a read that fails stores the error
// the next write clones; a read that fails sends an alert), so that aliasing
// is a data race: an agent whose link dropped while it was sending aborted
// with "memory allocation of 139706360728920 bytes failed" inside
// `<rustls::Error as Clone>::clone` (eclipse-zenoh/zenoh#2557).
//
// `DuplexStream` instead locks the stream for the length of one `poll_*`
// call, so rustls only ever sees one caller at a time, and hands the stream
// a waker that wakes both the reader and the writer: a read may do write I/O
// (an alert) and a write may wait on what a read registered, so whichever
// task's registration the socket keeps, both are woken and re-poll.
//
// SPDX-License-Identifier: EPL-2.0 OR Apache-2.0

use std::{
    future::poll_fn,
    io,
    pin::Pin,
    sync::{Arc, Mutex, MutexGuard},
    task::{Context, Poll, Wake, Waker},
};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};

/// Which side of the link a poll comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Side {
    Reader,
    Writer,
}

/// The wakers of the task currently reading and the task currently writing.
#[derive(Default)]
struct BothWakers {
    reader: Mutex<Option<Waker>>,
    writer: Mutex<Option<Waker>>,
}

impl BothWakers {
    fn slot(&self, side: Side) -> &Mutex<Option<Waker>> {
        match side {
            Side::Reader => &self.reader,
            Side::Writer => &self.writer,
        }
    }

    /// Records `waker` as the one to wake for `side`.
    fn register(&self, side: Side, waker: &Waker) {
        let mut slot = lock(self.slot(side));
        match slot.as_ref() {
            Some(current) if current.will_wake(waker) => {}
            _ => *slot = Some(waker.clone()),
        }
    }
}

impl Wake for BothWakers {
    fn wake(self: Arc<Self>) {
        self.wake_by_ref();
    }

    fn wake_by_ref(self: &Arc<Self>) {
        for side in [Side::Reader, Side::Writer] {
            if let Some(waker) = lock(self.slot(side)).as_ref() {
                waker.wake_by_ref();
            }
        }
    }
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding the lock leaves no invariant half-updated that a
    // later poll relies on (rustls reports a broken connection as an error).
    mutex
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A byte stream shared by at most one reader and one writer at a time.
///
/// Reads and writes take `&self`. Each poll holds the stream's lock only
/// while it runs, never across an `await`, so a pending read does not keep a
/// write from making progress.
pub(crate) struct DuplexStream<S> {
    stream: Mutex<S>,
    wakers: Arc<BothWakers>,
    waker: Waker,
}

impl<S: AsyncRead + AsyncWrite + Unpin> DuplexStream<S> {
    pub(crate) fn new(stream: S) -> Self {
        let wakers = Arc::new(BothWakers::default());
        let waker = Waker::from(wakers.clone());
        Self {
            stream: Mutex::new(stream),
            wakers,
            waker,
        }
    }

    /// The stream, for calls that need no I/O (socket options, peer certs).
    pub(crate) fn lock(&self) -> MutexGuard<'_, S> {
        lock(&self.stream)
    }

    /// The stream when nothing else can reach it (drop).
    pub(crate) fn get_mut(&mut self) -> &mut S {
        self.stream
            .get_mut()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn poll_with<T>(
        &self,
        side: Side,
        cx: &mut Context<'_>,
        op: impl FnOnce(Pin<&mut S>, &mut Context<'_>) -> Poll<T>,
    ) -> Poll<T> {
        self.wakers.register(side, cx.waker());
        let mut shared = Context::from_waker(&self.waker);
        let mut stream = self.lock();
        op(Pin::new(&mut *stream), &mut shared)
    }

    /// Reads what is there, up to `buf.len()` bytes; 0 means end of stream.
    pub(crate) async fn read(&self, buf: &mut [u8]) -> io::Result<usize> {
        let mut buf = ReadBuf::new(buf);
        poll_fn(|cx| {
            self.poll_with(Side::Reader, cx, |stream, cx| {
                stream.poll_read(cx, &mut buf)
            })
        })
        .await?;
        Ok(buf.filled().len())
    }

    /// Fills `buf` exactly, or fails with `UnexpectedEof`.
    pub(crate) async fn read_exact(&self, buf: &mut [u8]) -> io::Result<()> {
        let mut filled = 0;
        while filled < buf.len() {
            match self.read(&mut buf[filled..]).await? {
                0 => {
                    return Err(io::Error::new(
                        io::ErrorKind::UnexpectedEof,
                        format!("stream ended after {filled} of {} bytes", buf.len()),
                    ))
                }
                n => filled += n,
            }
        }
        Ok(())
    }

    /// Writes some of `buf`; returns how many bytes were taken.
    pub(crate) async fn write(&self, buf: &[u8]) -> io::Result<usize> {
        poll_fn(|cx| self.poll_with(Side::Writer, cx, |stream, cx| stream.poll_write(cx, buf)))
            .await
    }

    /// Writes all of `buf`, or fails with `WriteZero` if the stream takes none.
    pub(crate) async fn write_all(&self, mut buf: &[u8]) -> io::Result<()> {
        while !buf.is_empty() {
            match self.write(buf).await? {
                0 => {
                    return Err(io::Error::new(
                        io::ErrorKind::WriteZero,
                        "the stream took no bytes",
                    ))
                }
                n => buf = &buf[n..],
            }
        }
        Ok(())
    }

    /// Flushes what the stream buffered.
    pub(crate) async fn flush(&self) -> io::Result<()> {
        poll_fn(|cx| self.poll_with(Side::Writer, cx, |stream, cx| stream.poll_flush(cx))).await
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use tokio::{
        io::AsyncWriteExt,
        net::{TcpListener, TcpStream},
    };

    use super::*;

    async fn tcp_pair() -> (TcpStream, TcpStream) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (client, server) = tokio::join!(TcpStream::connect(addr), listener.accept());
        (client.unwrap(), server.unwrap().0)
    }

    fn pattern(len: usize, seed: u8) -> Vec<u8> {
        (0..len)
            .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
            .collect()
    }

    /// Both ends read and write 8 MiB at the same time through `&self`, in
    /// uneven chunks; every byte arrives in order and nothing hangs (a lost
    /// wake-up would stall a side until the timeout).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn full_duplex_transfer_arrives_whole_on_both_ends() {
        const LEN: usize = 8 << 20;
        let (a, b) = tcp_pair().await;
        let a = Arc::new(DuplexStream::new(a));
        let b = Arc::new(DuplexStream::new(b));

        let transfer = |from: Arc<DuplexStream<TcpStream>>,
                        to: Arc<DuplexStream<TcpStream>>,
                        seed: u8| async move {
            let sent = pattern(LEN, seed);
            let expected = sent.clone();
            let writer = tokio::spawn(async move {
                for chunk in sent.chunks(65_521) {
                    from.write_all(chunk).await.unwrap();
                }
                from.flush().await.unwrap();
            });
            let reader = tokio::spawn(async move {
                let mut got = vec![0u8; LEN];
                let mut at = 0;
                while at < LEN {
                    let end = (at + 4_099).min(LEN);
                    to.read_exact(&mut got[at..end]).await.unwrap();
                    at = end;
                }
                got
            });
            writer.await.unwrap();
            assert_eq!(
                reader.await.unwrap(),
                expected,
                "bytes arrived out of order"
            );
        };

        tokio::time::timeout(Duration::from_secs(60), async {
            tokio::join!(transfer(a.clone(), b.clone(), 1), transfer(b, a, 2));
        })
        .await
        .expect("a full-duplex transfer stalled");
    }

    /// A peer that goes away ends a blocked read with an error or end of
    /// stream, and a read_exact that cannot be filled names the shortfall.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_peer_that_closes_ends_a_pending_read_exact_with_unexpected_eof() {
        let (a, mut b) = tcp_pair().await;
        let a = Arc::new(DuplexStream::new(a));
        let reader = {
            let a = a.clone();
            tokio::spawn(async move {
                let mut buf = [0u8; 16];
                a.read_exact(&mut buf).await
            })
        };
        b.write_all(&[7u8; 5]).await.unwrap();
        b.shutdown().await.unwrap();
        drop(b);
        let err = tokio::time::timeout(Duration::from_secs(10), reader)
            .await
            .expect("the read did not notice the peer closing")
            .unwrap()
            .unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::UnexpectedEof);
        assert!(err.to_string().contains("after 5 of 16 bytes"), "{err}");
    }
}
