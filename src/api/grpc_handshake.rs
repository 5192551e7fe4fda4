//! The gRPC listener's accept loop: a connection reaches tonic only once it has sent the HTTP/2 preface, and
//! no more than `--max-connections` are open at once (see [`super::connection_cap`]).

use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use futures::Stream;
use prometheus::IntCounter;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::OwnedSemaphorePermit;
use tonic::transport::server::{Connected, TcpConnectInfo};

use super::connection_cap::{Admission, ConnectionCap};

/// Accepted connections, handed to tonic once they have sent the 24-byte HTTP/2 preface; one that does not
/// within `timeout` is closed. (HTTP/2 keepalive pings start only after the handshake, so without this a
/// connection that never speaks would be held forever.) Waiting happens per connection, off the accept loop.
/// `refused` counts the connections closed on arrival past the cap.
pub fn handshaken(
    listener: TcpListener,
    timeout: Duration,
    max_connections: usize,
    refused: IntCounter,
) -> impl Stream<Item = std::io::Result<Preread>> {
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    // No probe reserve: the probes are HTTP.
    let cap = ConnectionCap::new(max_connections, 0);
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                accepted = listener.accept() => accepted,
                // tonic has stopped taking connections (shutdown): stop listening.
                _ = tx.closed() => return,
            };
            let mut stream = match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // Out of descriptors and the like: wait instead of spinning.
                    tracing::warn!(error = %e, "gRPC accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let Admission::Full(slot) = cap.admit() else {
                refused.inc();
                tracing::debug!("gRPC connection refused: over --max-connections");
                continue;
            };
            let tx = tx.clone();
            tokio::spawn(async move {
                use tokio::io::AsyncReadExt as _;
                let mut head = vec![0u8; Preread::PREFACE_LEN];
                if let Ok(Ok(_)) = tokio::time::timeout(timeout, stream.read_exact(&mut head)).await {
                    let _ = tx.send(Ok(Preread { stream, head, pos: 0, _slot: slot })).await;
                }
            });
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// A connection whose first bytes were read before tonic got it: they are read again first.
pub struct Preread {
    stream: TcpStream,
    head: Vec<u8>,
    pos: usize,
    /// The connection's place under the cap, given back when tonic drops the connection.
    _slot: OwnedSemaphorePermit,
}

impl Preread {
    const PREFACE_LEN: usize = 24;
}

impl AsyncRead for Preread {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        if self.pos < self.head.len() {
            let n = buf.remaining().min(self.head.len() - self.pos);
            let pos = self.pos;
            buf.put_slice(&self.head[pos..pos + n]);
            self.pos += n;
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Preread {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

impl Connected for Preread {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.connect_info()
    }
}
