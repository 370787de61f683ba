//! The service's accepted TCP connections, under limits that keep a crowd
//! from starving training: at most `max` open at once (past it a new
//! connection is closed as soon as it is accepted), each closed if it sends
//! no byte within a first-byte timeout (idle and slowloris connections
//! cannot hold descriptors and tasks), with TCP_NODELAY and TCP keepalive
//! set here because tonic ignores its own TCP settings for a custom
//! incoming stream.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Sleep;
use tokio_stream::Stream;
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::metrics::Metrics;

/// After an accept error (e.g. out of descriptors) the listener pauses this
/// long instead of spinning.
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_millis(100);

/// Accepted connections of `listener`, limited as the module doc says.
pub fn limited(
    listener: TcpListener,
    max: usize,
    first_byte: Duration,
    keepalive: Duration,
    metrics: Arc<Metrics>,
) -> Incoming {
    Incoming {
        listener,
        permits: Arc::new(Semaphore::new(max)),
        max,
        first_byte,
        keepalive,
        pause: None,
        metrics,
    }
}

/// The stream [`limited`] returns.
pub struct Incoming {
    listener: TcpListener,
    permits: Arc<Semaphore>,
    max: usize,
    first_byte: Duration,
    keepalive: Duration,
    pause: Option<Pin<Box<Sleep>>>,
    metrics: Arc<Metrics>,
}

impl Incoming {
    fn configure(&self, stream: &TcpStream) {
        // Best effort: a socket that refuses an option still works.
        let _ = stream.set_nodelay(true);
        let keepalive = socket2::TcpKeepalive::new().with_time(self.keepalive);
        let _ = socket2::SockRef::from(stream).set_tcp_keepalive(&keepalive);
    }
}

impl Stream for Incoming {
    type Item = io::Result<Limited>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = &mut *self;
        if let Some(pause) = this.pause.as_mut() {
            if pause.as_mut().poll(cx).is_pending() {
                return Poll::Pending;
            }
            this.pause = None;
        }
        loop {
            match this.listener.poll_accept(cx) {
                Poll::Pending => return Poll::Pending,
                Poll::Ready(Err(err)) => {
                    this.pause = Some(Box::pin(tokio::time::sleep(ACCEPT_ERROR_PAUSE)));
                    return Poll::Ready(Some(Err(err)));
                }
                Poll::Ready(Ok((stream, peer))) => match this.permits.clone().try_acquire_owned() {
                    Ok(permit) => {
                        this.configure(&stream);
                        return Poll::Ready(Some(Ok(Limited {
                            inner: stream,
                            _permit: permit,
                            first_byte: Some(Box::pin(tokio::time::sleep(this.first_byte))),
                        })));
                    }
                    Err(_) => {
                        let n = this.metrics.inc_connections_refused();
                        // One line per power of two: a flood cannot flood
                        // the log too.
                        if n.is_power_of_two() {
                            tracing::warn!(%peer, max = this.max, refused = n, "connection limit reached; closing new connections");
                        }
                        drop(stream);
                    }
                },
            }
        }
    }
}

/// One accepted connection; dropping it frees its place under the limit.
pub struct Limited {
    inner: TcpStream,
    _permit: OwnedSemaphorePermit,
    /// Until the first byte arrives.
    first_byte: Option<Pin<Box<Sleep>>>,
}

impl AsyncRead for Limited {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = &mut *self;
        let before = buf.filled().len();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    this.first_byte = None;
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(err)) => Poll::Ready(Err(err)),
            Poll::Pending => {
                let expired = this
                    .first_byte
                    .as_mut()
                    .is_some_and(|deadline| deadline.as_mut().poll(cx).is_ready());
                if expired {
                    Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        "the connection sent nothing within the first-byte timeout",
                    )))
                } else {
                    Poll::Pending
                }
            }
        }
    }
}

impl AsyncWrite for Limited {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

impl Connected for Limited {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.inner.connect_info()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio_stream::StreamExt;

    #[tokio::test]
    async fn past_the_limit_connections_close_and_silent_ones_time_out() {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let metrics = Arc::new(Metrics::new());
        let mut incoming = limited(
            listener,
            2,
            Duration::from_millis(300),
            Duration::from_secs(60),
            metrics.clone(),
        );
        let server = tokio::spawn(async move {
            let mut held = Vec::new();
            while let Some(conn) = incoming.next().await {
                let mut conn = conn.expect("accepted");
                // Echo one read per connection (or its error) back as a
                // byte: 1 = data, 2 = timed out.
                held.push(tokio::spawn(async move {
                    let mut b = [0u8; 1];
                    let code = match conn.read(&mut b).await {
                        Ok(n) if n > 0 => 1u8,
                        Ok(_) => 0,
                        Err(e) if e.kind() == io::ErrorKind::TimedOut => 2,
                        Err(_) => 3,
                    };
                    let _ = conn.write_all(&[code]).await;
                    tokio::time::sleep(Duration::from_secs(5)).await;
                }));
            }
        });
        let mut talker = TcpStream::connect(addr).await.expect("connect 1");
        let mut silent = TcpStream::connect(addr).await.expect("connect 2");
        tokio::time::sleep(Duration::from_millis(50)).await;
        // The third is accepted by the kernel, then closed by the limit.
        let mut third = TcpStream::connect(addr).await.expect("connect 3");
        let mut b = [9u8; 1];
        let n = tokio::time::timeout(Duration::from_secs(2), third.read(&mut b))
            .await
            .expect("closed promptly");
        assert!(matches!(n, Ok(0) | Err(_)), "{n:?}");
        talker.write_all(b"x").await.expect("write");
        talker.read_exact(&mut b).await.expect("echo");
        assert_eq!(b[0], 1);
        silent.read_exact(&mut b).await.expect("timed-out code");
        assert_eq!(b[0], 2);
        assert!(metrics
            .render()
            .contains("bimrl_connections_refused_total 1"));
        server.abort();
    }
}
