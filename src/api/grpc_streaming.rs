//! How a streaming call (`PredictStream`, KServe `ModelStreamInfer`) is answered: each inbound message in
//! order, a bounded number at once ([`answer_in_order`]), and the inbound side ended after a silence
//! ([`IdleCut`]): once none of the stream's messages is being answered and no new one arrives for the idle time,
//! it yields `DEADLINE_EXCEEDED` (`body_timeout`, as HTTP answers a body that stops arriving) and ends. A client
//! that went quiet without closing its call does not hold the stream, and the points its scans keep, until its
//! connection dies; time spent waiting for the server's own answers never counts, however slow they are.
//!
//! The other direction is bounded too ([`delivered`]): a client that stops *reading* its answers (HTTP/2 flow
//! control then stops the transport from polling the stream, so no timer inside it would run) has the stream's
//! work dropped once an answer waits `limits.idle` to be taken, its scans and their points given back, and is
//! told `DEADLINE_EXCEEDED` `reader_stalled` after the answers it was already sent.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;

use futures::{Stream, StreamExt as _};
use tokio::time::Sleep;
use tonic::Status;

use super::status::to_status;
use crate::error::Error;

/// The answers of a streaming call, as tonic's server traits name them.
pub type StreamOf<T> = Pin<Box<dyn Stream<Item = std::result::Result<T, Status>> + Send + 'static>>;

/// What bounds one streaming call: its messages answered at once, and the silence it may keep.
#[derive(Debug, Clone, Copy)]
pub struct StreamLimits {
    pub concurrency: usize,
    pub idle: Duration,
}

impl StreamLimits {
    pub fn new(concurrency: usize, idle: Duration) -> Self {
        Self { concurrency: concurrency.max(1), idle }
    }
}

/// `answer` of each message of `inbound`, in order, at most `limits.concurrency` at once. `answer` itself runs
/// as each message is pulled, in arrival order (what must happen in that order goes there); the future it
/// returns is the work that overlaps. Messages are pulled only while fewer are in flight and only as fast as the
/// answers are taken, and the inbound side is ended after `limits.idle` of silence with none in flight.
pub fn answer_in_order<S, T, F, Fut>(
    inbound: S,
    limits: StreamLimits,
    mut answer: F,
) -> impl Stream<Item = Fut::Output> + Send + 'static
where
    S: Stream<Item = Result<T, Status>> + Unpin + Send + 'static,
    F: FnMut(Result<T, Status>) -> Fut + Send + 'static,
    Fut: Future + Send + 'static,
    Fut::Output: Send + 'static,
{
    let in_progress = InProgress::default();
    IdleCut::new(inbound, limits.idle, in_progress.clone())
        .map(move |item| {
            let answering = in_progress.answering();
            let work = answer(item);
            async move {
                let answer = work.await;
                drop(answering);
                answer
            }
        })
        .buffered(limits.concurrency)
}

/// `answers` as the transport takes them, with the stream driven apart from the transport: once an answer has
/// waited `limits.idle` for the transport to take it (the client stopped reading), `answers` is dropped — its
/// inbound side, its work and everything it holds — and the stream ends, after what was already handed over,
/// with [`Error::ReaderStalled`] (handed to `on_stall`, to be counted). At most one answer waits beside the one the
/// transport is sending.
pub fn delivered<S, T>(
    answers: S,
    limits: StreamLimits,
    on_stall: impl FnOnce(&Error) + Send + 'static,
) -> impl Stream<Item = Result<T, Status>> + Send + 'static
where
    S: Stream<Item = Result<T, Status>> + Send + 'static,
    T: Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let (stalled_tx, stalled_rx) = tokio::sync::oneshot::channel();
    tokio::spawn(async move {
        let mut answers = std::pin::pin!(answers);
        loop {
            // Wait for room before computing the next answer, so a stalled reader stops the work too.
            let slot = match tokio::time::timeout(limits.idle, tx.reserve()).await {
                Ok(Ok(slot)) => slot,
                // The call is gone: nobody to answer.
                Ok(Err(_)) => return,
                Err(_) => {
                    let e = Error::ReaderStalled(limits.idle);
                    on_stall(&e);
                    let _ = stalled_tx.send(to_status(&e));
                    return;
                }
            };
            // A client that leaves (the transport drops the receiver) stops the answer being computed.
            let answer = tokio::select! {
                answer = answers.next() => answer,
                _ = tx.closed() => return,
            };
            match answer {
                Some(answer) => slot.send(answer),
                None => return,
            }
        }
    });
    let stalled = futures::stream::once(stalled_rx).filter_map(|r| futures::future::ready(r.ok().map(Err)));
    tokio_stream::wrappers::ReceiverStream::new(rx).chain(stalled)
}

/// How many of a stream's messages are being answered; each holds a [`Answering`] until its answer is done.
#[derive(Clone, Default)]
struct InProgress(Arc<AtomicUsize>);

impl InProgress {
    fn answering(&self) -> Answering {
        self.0.fetch_add(1, Ordering::AcqRel);
        Answering(self.0.clone())
    }

    fn any(&self) -> bool {
        self.0.load(Ordering::Acquire) > 0
    }
}

/// One message being answered; dropped when its answer is done (or abandoned).
struct Answering(Arc<AtomicUsize>);

impl Drop for Answering {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// `inner`, ended with `DEADLINE_EXCEEDED` after `idle` without a message while nothing of `in_progress` is.
struct IdleCut<S> {
    inner: S,
    idle: Duration,
    in_progress: InProgress,
    silence: Option<Pin<Box<Sleep>>>,
    cut: bool,
}

impl<S> IdleCut<S> {
    fn new(inner: S, idle: Duration, in_progress: InProgress) -> Self {
        Self { inner, idle, in_progress, silence: None, cut: false }
    }
}

impl<S, T> Stream for IdleCut<S>
where
    S: Stream<Item = Result<T, Status>> + Unpin,
{
    type Item = Result<T, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = &mut *self;
        if this.cut {
            return Poll::Ready(None);
        }
        if let Poll::Ready(item) = Pin::new(&mut this.inner).poll_next(cx) {
            this.silence = None;
            return Poll::Ready(item);
        }
        // The stream is polled again as each answer leaves, so the silence starts once the last one has.
        if this.in_progress.any() {
            this.silence = None;
            return Poll::Pending;
        }
        let idle = this.idle;
        let silence = this.silence.get_or_insert_with(|| Box::pin(tokio::time::sleep(idle)));
        match silence.as_mut().poll(cx) {
            Poll::Ready(()) => {
                this.cut = true;
                Poll::Ready(Some(Err(to_status(&Error::BodyTimeout(idle)))))
            }
            Poll::Pending => Poll::Pending,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stream of answers 1, 2, 3, ... (or of none ever, `yields` false) that records when it is dropped.
    struct Answers {
        next: u32,
        yields: bool,
        dropped: Arc<std::sync::atomic::AtomicBool>,
    }

    impl Answers {
        fn new(yields: bool) -> (Self, Arc<std::sync::atomic::AtomicBool>) {
            let dropped = Arc::new(std::sync::atomic::AtomicBool::new(false));
            (Self { next: 0, yields, dropped: dropped.clone() }, dropped)
        }
    }

    impl Stream for Answers {
        type Item = Result<u32, Status>;
        fn poll_next(mut self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<Option<Self::Item>> {
            if !self.yields {
                return Poll::Pending;
            }
            self.next += 1;
            Poll::Ready(Some(Ok(self.next)))
        }
    }

    impl Drop for Answers {
        fn drop(&mut self) {
            self.dropped.store(true, Ordering::Release);
        }
    }

    #[tokio::test(start_paused = true)]
    async fn a_reader_that_stops_taking_answers_has_the_stream_dropped_and_is_told_why() {
        let (answers, dropped) = Answers::new(true);
        let limits = StreamLimits::new(1, Duration::from_secs(30));
        let stalls = Arc::new(AtomicUsize::new(0));
        let counted = stalls.clone();
        let mut out = Box::pin(delivered(answers, limits, move |_| {
            counted.fetch_add(1, Ordering::AcqRel);
        }));
        assert_eq!(out.next().await.unwrap().unwrap(), 1);
        assert_eq!(out.next().await.unwrap().unwrap(), 2, "a reader that keeps reading is never cut");
        // The reader stops: nothing is taken for a while.
        tokio::time::sleep(Duration::from_secs(29)).await;
        assert!(!dropped.load(Ordering::Acquire), "dropped before the idle time");
        tokio::time::sleep(Duration::from_secs(2)).await;
        assert!(dropped.load(Ordering::Acquire), "still held after the idle time");
        assert_eq!(stalls.load(Ordering::Acquire), 1);
        // What had been handed over still arrives, then the reason.
        assert_eq!(out.next().await.unwrap().unwrap(), 3);
        let e = out.next().await.unwrap().unwrap_err();
        assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
        assert_eq!(e.metadata().get("geoattn-error-kind").unwrap(), "reader_stalled");
        assert!(out.next().await.is_none());
    }

    #[tokio::test(start_paused = true)]
    async fn a_client_that_leaves_stops_the_answer_in_progress() {
        let (answers, dropped) = Answers::new(false);
        let out = delivered(answers, StreamLimits::new(1, Duration::from_secs(3600)), |_| {});
        tokio::time::sleep(Duration::from_secs(1)).await;
        assert!(!dropped.load(Ordering::Acquire));
        drop(out);
        tokio::time::sleep(Duration::from_millis(1)).await;
        assert!(dropped.load(Ordering::Acquire), "the work went on after its client left");
    }

    #[tokio::test(start_paused = true)]
    async fn a_stream_that_ends_ends_without_an_error() {
        let answers = futures::stream::iter([Ok::<u32, Status>(1), Ok(2)]);
        let out: Vec<_> =
            delivered(answers, StreamLimits::new(1, Duration::from_secs(1)), |_| panic!("no stall")).collect().await;
        assert_eq!(out.into_iter().map(Result::unwrap).collect::<Vec<_>>(), [1, 2]);
    }

    #[tokio::test(start_paused = true)]
    async fn a_silent_stream_is_cut_but_not_while_its_messages_are_answered() {
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel::<Result<u32, Status>>();
        let in_progress = InProgress::default();
        let mut cut = IdleCut::new(
            tokio_stream::wrappers::UnboundedReceiverStream::new(rx),
            Duration::from_secs(10),
            in_progress.clone(),
        );
        tx.send(Ok(1)).unwrap();
        assert_eq!(cut.next().await.unwrap().unwrap(), 1);
        // An answer takes a minute: the silence does not count meanwhile.
        let answering = in_progress.answering();
        let waited = tokio::time::timeout(Duration::from_secs(60), cut.next()).await;
        assert!(waited.is_err(), "cut while a message was being answered");
        drop(answering);
        tx.send(Ok(2)).unwrap();
        assert_eq!(cut.next().await.unwrap().unwrap(), 2, "a message within the idle time goes through");
        let started = tokio::time::Instant::now();
        let e = cut.next().await.unwrap().unwrap_err();
        assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
        assert_eq!(e.metadata().get("geoattn-error-kind").unwrap(), "body_timeout");
        assert_eq!(started.elapsed(), Duration::from_secs(10));
        assert!(cut.next().await.is_none(), "and ends");
    }
}
