//! Dynamic batching: one queue and one task per model. Patches from concurrent requests wait in a bounded
//! queue; the task takes up to `max_batch` of them, waiting at most `max_delay` for the batch to fill,
//! and runs the batch on a blocking thread, up to the model's `concurrency` batches at once (while all are
//! busy the queue fills, and the next batch is taken when one finishes). A batch that has the model to itself
//! (no other running, none waiting) may run spread over every worker's cores, holding them all meanwhile: one
//! patch on one core of an idle machine would leave the others idle. A patch whose requester has gone
//! (its receiver dropped) is discarded before it runs.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};

use super::in_flight::InFlight;
use super::model::OnnxModel;
use crate::error::Error;
use crate::metrics::Metrics;

/// What a batcher runs: a network over `[b, n, 3]` patches answering `values_per_point` floats per point.
pub trait PatchModel: Send + Sync + 'static {
    fn values_per_point(&self) -> usize;
    fn run(&self, points: Vec<f32>, b: usize, n: usize) -> Result<Vec<f32>, String>;
    /// Batches `run` may be given at once (from different threads).
    fn concurrency(&self) -> usize {
        1
    }
    /// Run a batch that has the model to itself: nothing else running, nothing waiting. A model may spread it
    /// over the cores of all its `concurrency` workers (`widens_alone`); the batcher holds them all meanwhile.
    fn run_alone(&self, points: Vec<f32>, b: usize, n: usize) -> Result<Vec<f32>, String> {
        self.run(points, b, n)
    }
    /// Whether `run_alone` uses more cores than `run`.
    fn widens_alone(&self) -> bool {
        false
    }
}

impl PatchModel for OnnxModel {
    fn values_per_point(&self) -> usize {
        self.card.values_per_point()
    }

    fn run(&self, points: Vec<f32>, b: usize, n: usize) -> Result<Vec<f32>, String> {
        OnnxModel::run(self, points, b, n)
    }

    fn concurrency(&self) -> usize {
        self.sessions()
    }

    fn run_alone(&self, points: Vec<f32>, b: usize, n: usize) -> Result<Vec<f32>, String> {
        OnnxModel::run_alone(self, points, b, n)
    }

    fn widens_alone(&self) -> bool {
        self.has_solo_session()
    }
}

#[derive(Debug, Clone, Copy)]
pub struct BatchConfig {
    pub max_batch: usize,
    pub max_delay: Duration,
    /// Patches that may wait in the queue; beyond it new requests are refused (overload).
    pub queue_capacity: usize,
}

/// What one patch got back.
#[derive(Debug)]
pub struct PatchResult {
    /// The model's values for the patch's points (`values_per_point` each).
    pub values: Vec<f32>,
    /// Time from enqueue to the start of its batch.
    pub queued: Duration,
    /// Duration of the batch it ran in, and that batch's id (to count shared batches once).
    pub inference: Duration,
    pub batch_id: u64,
}

struct Job {
    /// The patch's points, 3 floats each: a batch takes patches of one size.
    points: Vec<f32>,
    /// More patches of the same request are on their way: a batch of this one is not alone.
    more_follow: bool,
    enqueued: Instant,
    reply: oneshot::Sender<Result<PatchResult, Error>>,
}

#[derive(Clone)]
pub struct Batcher {
    name: Arc<str>,
    tx: mpsc::Sender<Job>,
    depth: prometheus::IntGauge,
}

impl Batcher {
    /// Start the batching task for `model` on the current tokio runtime.
    /// `in_flight` counts the requests in progress: a batch runs alone only while its request is the only one.
    pub fn spawn(
        name: String,
        model: Arc<dyn PatchModel>,
        config: BatchConfig,
        in_flight: InFlight,
        metrics: Metrics,
    ) -> Self {
        let (tx, rx) = mpsc::channel(config.queue_capacity.max(1));
        let name: Arc<str> = name.into();
        let depth = metrics.queue_depth.with_label_values(&[&name]);
        tokio::spawn(run(name.clone(), model, config, in_flight, rx, metrics));
        Self { name, tx, depth }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Patches waiting right now.
    pub fn depth(&self) -> usize {
        // Not exact under concurrency, which is fine for a gauge.
        self.tx.max_capacity() - self.tx.capacity()
    }

    /// Queue `patches` (each its points' 3 coordinates; `patch_points` points, or fewer for a cloud smaller than
    /// a patch). A request is admitted only if the queue has room for
    /// its first patch right now, otherwise it is refused with [`Error::Overloaded`]; once admitted, its
    /// remaining patches wait for room (back-pressure) so that one large cloud is not refused halfway.
    /// Dropping the returned receivers withdraws the patches that have not run yet.
    pub async fn submit(
        &self,
        patches: impl IntoIterator<Item = Vec<f32>>,
    ) -> Result<Vec<oneshot::Receiver<Result<PatchResult, Error>>>, Error> {
        let mut receivers = Vec::new();
        let mut patches = patches.into_iter().enumerate().peekable();
        while let Some((i, points)) = patches.next() {
            let (reply, rx) = oneshot::channel();
            let job = Job { points, more_follow: patches.peek().is_some(), enqueued: Instant::now(), reply };
            if i == 0 {
                self.tx.try_send(job).map_err(|e| match e {
                    mpsc::error::TrySendError::Full(_) => Error::Overloaded { queue: self.name.to_string() },
                    mpsc::error::TrySendError::Closed(_) => {
                        Error::Internal(format!("the {} batcher has stopped", self.name))
                    }
                })?;
            } else {
                self.tx
                    .send(job)
                    .await
                    .map_err(|_| Error::Internal(format!("the {} batcher has stopped", self.name)))?;
            }
            receivers.push(rx);
        }
        self.depth.set(self.depth() as i64);
        Ok(receivers)
    }
}

async fn run(
    name: Arc<str>,
    model: Arc<dyn PatchModel>,
    config: BatchConfig,
    in_flight: InFlight,
    mut rx: mpsc::Receiver<Job>,
    metrics: Metrics,
) {
    let mut batch_id = 0u64;
    // A patch of another size than the batch being filled waits to start the next one.
    let mut next: Option<Job> = None;
    let depth = metrics.queue_depth.with_label_values(&[&name]);
    let concurrency = model.concurrency().max(1);
    let workers = Arc::new(tokio::sync::Semaphore::new(concurrency));
    loop {
        let first = match next.take() {
            Some(job) => job,
            None => match rx.recv().await {
                Some(job) => job,
                None => break,
            },
        };
        // Wait for a free worker first: the batch fills with what queues up meanwhile.
        let Ok(worker) = workers.clone().acquire_owned().await else { break };
        let size = first.points.len();
        let mut jobs = vec![first];
        let deadline = tokio::time::Instant::now() + config.max_delay;
        while jobs.len() < config.max_batch.max(1) {
            let job = match rx.try_recv() {
                Ok(job) => job,
                Err(mpsc::error::TryRecvError::Disconnected) => break,
                Err(mpsc::error::TryRecvError::Empty) => {
                    if config.max_delay.is_zero() {
                        break;
                    }
                    match tokio::time::timeout_at(deadline, rx.recv()).await {
                        Ok(Some(job)) => job,
                        _ => break,
                    }
                }
            };
            if job.points.len() != size {
                next = Some(job);
                break;
            }
            jobs.push(job);
        }
        depth.set((rx.max_capacity() - rx.capacity()) as i64);

        let before = jobs.len();
        jobs.retain(|j| !j.reply.is_closed());
        let dropped = before - jobs.len();
        if dropped > 0 {
            metrics.patches_dropped.with_label_values(&[&name]).inc_by(dropped as u64);
        }
        if jobs.is_empty() {
            continue;
        }

        // Alone: no other batch running (every other worker free), none waiting, none on its way and no other
        // request in progress. It then takes the other workers too, so that no batch starts on their cores
        // while it runs.
        let lone = rx.is_empty() && next.is_none() && !jobs.iter().any(|j| j.more_follow) && in_flight.count() <= 1;
        let others = if model.widens_alone() && lone {
            workers.clone().try_acquire_many_owned(concurrency as u32 - 1).ok()
        } else {
            None
        };

        batch_id += 1;
        let (b, n) = (jobs.len(), size / 3);
        let per_patch = n * model.values_per_point();
        let started = Instant::now();
        let mut input = Vec::with_capacity(b * size);
        for job in &jobs {
            input.extend_from_slice(&job.points);
        }
        metrics.batch_size.with_label_values(&[&name]).observe(b as f64);
        for job in &jobs {
            metrics
                .queue_seconds
                .with_label_values(&[&name])
                .observe(started.duration_since(job.enqueued).as_secs_f64());
        }
        let m = model.clone();
        let (name, metrics) = (name.clone(), metrics.clone());
        tokio::spawn(async move {
            // spawn_blocking turns a panic inside ONNX Runtime glue into a JoinError instead of killing the task.
            let alone = others.is_some();
            if alone {
                metrics.solo_batches.with_label_values(&[&name]).inc();
            }
            let result =
                tokio::task::spawn_blocking(move || if alone { m.run_alone(input, b, n) } else { m.run(input, b, n) })
                    .await;
            drop((worker, others));
            answer(&name, &metrics, jobs, result, started, batch_id, per_patch);
        });
    }
    // Let running batches finish and answer before the batcher is gone.
    let _ = workers.acquire_many(concurrency as u32).await;
    tracing::debug!(model = %name, "batcher stopped");
}

/// Send each job of a finished batch its answer, or the batch's error.
fn answer(
    name: &str,
    metrics: &Metrics,
    jobs: Vec<Job>,
    result: Result<Result<Vec<f32>, String>, tokio::task::JoinError>,
    started: Instant,
    batch_id: u64,
    per_patch: usize,
) {
    let b = jobs.len();
    let elapsed = started.elapsed();
    metrics.inference_seconds.with_label_values(&[&name]).observe(elapsed.as_secs_f64());
    match result {
        Ok(Ok(values)) if values.len() == b * per_patch => {
            for (job, chunk) in jobs.into_iter().zip(values.chunks_exact(per_patch)) {
                let _ = job.reply.send(Ok(PatchResult {
                    values: chunk.to_vec(),
                    queued: started.duration_since(job.enqueued),
                    inference: elapsed,
                    batch_id,
                }));
            }
        }
        Ok(Ok(values)) => {
            let message = format!("{} values for {b} patches of {per_patch}", values.len());
            tracing::error!(model = %name, %message, "batch answered the wrong size");
            for job in jobs {
                let _ = job.reply.send(Err(Error::Inference(message.clone())));
            }
        }
        Ok(Err(message)) => {
            tracing::error!(model = %name, %message, "batch failed");
            for job in jobs {
                let _ = job.reply.send(Err(Error::Inference(message.clone())));
            }
        }
        Err(join) => {
            tracing::error!(model = %name, error = %join, "batch panicked");
            for job in jobs {
                let _ = job.reply.send(Err(Error::Internal(format!("inference of {name} panicked"))));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Mutex;

    use super::*;

    /// Answers each point's x coordinate, after `delay` and once `gate` is open; records batch sizes; panics
    /// on a NaN input.
    struct Fake {
        delay: Duration,
        batches: Mutex<Vec<usize>>,
        seen: Mutex<Vec<f32>>,
        /// Batches that have started.
        started: std::sync::atomic::AtomicUsize,
        gate: Gate,
    }

    /// Holds every batch until opened, so that a test knows a batch is running while it queues more.
    struct Gate {
        open: Mutex<bool>,
        opened: std::sync::Condvar,
    }

    impl Gate {
        fn new(open: bool) -> Self {
            Self { open: Mutex::new(open), opened: std::sync::Condvar::new() }
        }

        fn open(&self) {
            *self.open.lock().unwrap() = true;
            self.opened.notify_all();
        }

        fn wait(&self) {
            let open = self.open.lock().unwrap();
            drop(self.opened.wait_while(open, |open| !*open).unwrap());
        }
    }

    impl PatchModel for Fake {
        fn values_per_point(&self) -> usize {
            1
        }
        fn run(&self, points: Vec<f32>, b: usize, n: usize) -> Result<Vec<f32>, String> {
            assert!(!points[0].is_nan(), "the fake model panics on NaN");
            self.started.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            self.gate.wait();
            std::thread::sleep(self.delay);
            self.batches.lock().unwrap().push(b);
            self.seen.lock().unwrap().extend(points.chunks(n * 3).map(|p| p[0]));
            Ok(points.chunks_exact(3).map(|p| p[0]).collect())
        }
    }

    fn fake(delay_ms: u64) -> Arc<Fake> {
        Arc::new(Fake {
            delay: Duration::from_millis(delay_ms),
            batches: Mutex::default(),
            seen: Mutex::default(),
            started: Default::default(),
            gate: Gate::new(true),
        })
    }

    /// A fake whose batches wait for [`Gate::open`].
    fn held() -> Arc<Fake> {
        Arc::new(Fake { gate: Gate::new(false), ..Arc::into_inner(fake(0)).unwrap() })
    }

    /// Until the model has started `count` batches.
    async fn until_started(model: &Fake, count: usize) {
        let deadline = Instant::now() + Duration::from_secs(10);
        while model.started.load(std::sync::atomic::Ordering::SeqCst) < count {
            assert!(Instant::now() < deadline, "the batcher never ran a batch");
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }

    fn patch(id: f32) -> Vec<f32> {
        vec![id; 4 * 3]
    }

    fn config(max_batch: usize, delay_ms: u64, queue_capacity: usize) -> BatchConfig {
        BatchConfig { max_batch, max_delay: Duration::from_millis(delay_ms), queue_capacity }
    }

    async fn values(rx: oneshot::Receiver<Result<PatchResult, Error>>) -> Result<Vec<f32>, Error> {
        rx.await.expect("answered").map(|r| r.values)
    }

    #[tokio::test]
    async fn answers_reach_their_patch_and_batches_respect_the_maximum() {
        let model = fake(20);
        let batcher = Batcher::spawn("t".into(), model.clone(), config(4, 0, 64), InFlight::default(), Metrics::new());
        let rxs = batcher.submit((0..10).map(|i| patch(i as f32))).await.unwrap();
        for (i, rx) in rxs.into_iter().enumerate() {
            assert_eq!(values(rx).await.unwrap(), vec![i as f32; 4]);
        }
        let batches = model.batches.lock().unwrap().clone();
        assert_eq!(batches.iter().sum::<usize>(), 10);
        assert!(batches.iter().all(|&b| b <= 4), "{batches:?}");
        assert!(batches.len() < 10, "queued patches were batched: {batches:?}");
    }

    #[tokio::test]
    async fn a_batch_takes_patches_of_one_size() {
        // A small cloud's one patch (2 points) queued between a large cloud's (4 points each).
        let model = held();
        let batcher = Batcher::spawn("t".into(), model.clone(), config(8, 0, 64), InFlight::default(), Metrics::new());
        let mut rxs = batcher.submit([patch(0.0)]).await.unwrap();
        until_started(&model, 1).await;
        rxs.extend(batcher.submit([patch(1.0), patch(2.0)]).await.unwrap());
        rxs.extend(batcher.submit([vec![3.0; 2 * 3]]).await.unwrap());
        rxs.extend(batcher.submit([patch(4.0), patch(5.0)]).await.unwrap());
        model.gate.open();
        for (i, rx) in rxs.into_iter().enumerate() {
            let width = if i == 3 { 2 } else { 4 };
            assert_eq!(values(rx).await.unwrap(), vec![i as f32; width]);
        }
        // The first alone, then the two that queued before the small one, it, and the two after it.
        assert_eq!(*model.batches.lock().unwrap(), vec![1, 2, 1, 2]);
    }

    // On tokio's paused clock: the 20 ms between patches and the 300 ms delay are the runtime's, not the machine's.
    #[tokio::test(start_paused = true)]
    async fn waits_up_to_the_delay_for_a_batch_to_fill() {
        let model = fake(0);
        let batcher =
            Batcher::spawn("t".into(), model.clone(), config(8, 300, 64), InFlight::default(), Metrics::new());
        let mut rxs = Vec::new();
        for i in 0..3 {
            rxs.extend(batcher.submit([patch(i as f32)]).await.unwrap());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        for rx in rxs {
            values(rx).await.unwrap();
        }
        assert_eq!(*model.batches.lock().unwrap(), vec![3], "three patches 20 ms apart share one batch");
    }

    #[tokio::test]
    async fn patches_of_gone_requests_are_not_run() {
        let model = held();
        let metrics = Metrics::new();
        let batcher = Batcher::spawn("t".into(), model.clone(), config(1, 0, 64), InFlight::default(), metrics.clone());
        let a = batcher.submit([patch(1.0)]).await.unwrap();
        until_started(&model, 1).await; // patch 1 is running
        drop(batcher.submit([patch(2.0), patch(3.0), patch(4.0)]).await.unwrap()); // the client goes away
        let c = batcher.submit([patch(5.0)]).await.unwrap();
        model.gate.open();
        for rx in a.into_iter().chain(c) {
            values(rx).await.unwrap();
        }
        assert_eq!(*model.seen.lock().unwrap(), vec![1.0, 5.0]);
        assert_eq!(metrics.patches_dropped.with_label_values(&["t"]).get(), 3);
    }

    #[tokio::test]
    async fn a_full_queue_refuses_new_requests() {
        let model = held();
        let batcher = Batcher::spawn("t".into(), model.clone(), config(1, 0, 2), InFlight::default(), Metrics::new());
        let running = batcher.submit([patch(1.0)]).await.unwrap();
        until_started(&model, 1).await;
        let queued = batcher.submit([patch(2.0), patch(3.0)]).await.unwrap();
        assert_eq!(batcher.depth(), 2);
        match batcher.submit([patch(4.0)]).await {
            Err(Error::Overloaded { queue }) => assert_eq!(queue, "t"),
            other => panic!("expected overload, got {:?}", other.map(|v| v.len())),
        }
        model.gate.open();
        for rx in running.into_iter().chain(queued) {
            values(rx).await.unwrap();
        }
    }

    /// Two workers: records how many batches ran at the same time.
    struct TwoWorkers {
        running: std::sync::atomic::AtomicUsize,
        most: std::sync::atomic::AtomicUsize,
    }

    impl PatchModel for TwoWorkers {
        fn values_per_point(&self) -> usize {
            1
        }
        fn concurrency(&self) -> usize {
            2
        }
        fn run(&self, points: Vec<f32>, _b: usize, _n: usize) -> Result<Vec<f32>, String> {
            use std::sync::atomic::Ordering::SeqCst;
            let now = self.running.fetch_add(1, SeqCst) + 1;
            self.most.fetch_max(now, SeqCst);
            // Hold the batch until a second one has started (or long enough to say it never will).
            let until = Instant::now() + Duration::from_secs(5);
            while self.most.load(SeqCst) < 2 && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(1));
            }
            self.running.fetch_sub(1, SeqCst);
            Ok(points.chunks_exact(3).map(|p| p[0]).collect())
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn batches_run_on_as_many_workers_as_the_model_has() {
        let model = Arc::new(TwoWorkers { running: Default::default(), most: Default::default() });
        let batcher = Batcher::spawn("t".into(), model.clone(), config(1, 0, 64), InFlight::default(), Metrics::new());
        let rxs = batcher.submit((0..6).map(|i| patch(i as f32))).await.unwrap();
        for (i, rx) in rxs.into_iter().enumerate() {
            assert_eq!(values(rx).await.unwrap(), vec![i as f32; 4], "answers reach their patch");
        }
        assert_eq!(model.most.load(std::sync::atomic::Ordering::SeqCst), 2, "two batches ran at once, never three");
    }

    /// Two workers and a wider way to run a lone batch: records which batches ran alone and whether any batch
    /// ran beside one that was alone. Every batch waits for `gate`.
    struct Widening {
        gate: Gate,
        running: std::sync::atomic::AtomicUsize,
        alone_now: std::sync::atomic::AtomicBool,
        started: std::sync::atomic::AtomicUsize,
        runs: Mutex<Vec<bool>>,
        overlapped: std::sync::atomic::AtomicBool,
    }

    impl Widening {
        fn new(open: bool) -> Arc<Self> {
            Arc::new(Widening {
                gate: Gate::new(open),
                running: Default::default(),
                alone_now: Default::default(),
                started: Default::default(),
                runs: Mutex::default(),
                overlapped: Default::default(),
            })
        }

        fn batch(&self, points: Vec<f32>, alone: bool) -> Result<Vec<f32>, String> {
            use std::sync::atomic::Ordering::SeqCst;
            let others = self.running.fetch_add(1, SeqCst);
            if self.alone_now.load(SeqCst) || (alone && others > 0) {
                self.overlapped.store(true, SeqCst);
            }
            if alone {
                self.alone_now.store(true, SeqCst);
            }
            self.runs.lock().unwrap().push(alone);
            self.started.fetch_add(1, SeqCst);
            self.gate.wait();
            if alone {
                self.alone_now.store(false, SeqCst);
            }
            self.running.fetch_sub(1, SeqCst);
            Ok(points.chunks_exact(3).map(|p| p[0]).collect())
        }
    }

    impl PatchModel for Widening {
        fn values_per_point(&self) -> usize {
            1
        }
        fn concurrency(&self) -> usize {
            2
        }
        fn run(&self, points: Vec<f32>, _b: usize, _n: usize) -> Result<Vec<f32>, String> {
            self.batch(points, false)
        }
        fn run_alone(&self, points: Vec<f32>, _b: usize, _n: usize) -> Result<Vec<f32>, String> {
            self.batch(points, true)
        }
        fn widens_alone(&self) -> bool {
            true
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_lone_batch_runs_wide_and_nothing_runs_beside_it() {
        use std::sync::atomic::Ordering::SeqCst;
        let model = Widening::new(false);
        let metrics = Metrics::new();
        let batcher = Batcher::spawn("t".into(), model.clone(), config(1, 0, 64), InFlight::default(), metrics.clone());
        let first = batcher.submit([patch(0.0)]).await.unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        while model.started.load(SeqCst) < 1 {
            assert!(Instant::now() < deadline, "the batcher never ran a batch");
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        // More patches while the lone one runs: they wait for it, although a worker would be free.
        let more = batcher.submit((1..4).map(|i| patch(i as f32))).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let started_beside = model.started.load(SeqCst) - 1;
        model.gate.open();
        assert_eq!(started_beside, 0, "no batch started beside the lone one");
        for (i, rx) in first.into_iter().chain(more).enumerate() {
            assert_eq!(values(rx).await.unwrap(), vec![i as f32; 4], "answers reach their patch");
        }
        let runs = model.runs.lock().unwrap().clone();
        assert_eq!(runs.len(), 4);
        assert!(runs[0], "the first patch had the model to itself");
        assert_eq!(metrics.solo_batches.with_label_values(&["t"]).get(), runs.iter().filter(|&&a| a).count() as u64);
        assert!(!runs[1], "the next one had company waiting: one worker");
        assert!(!model.overlapped.load(SeqCst), "no batch ran beside a lone one: {runs:?}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_patches_of_a_larger_request_do_not_run_alone_until_its_last() {
        use std::sync::atomic::Ordering::SeqCst;
        let model = Widening::new(true);
        let batcher = Batcher::spawn("t".into(), model.clone(), config(1, 0, 64), InFlight::default(), Metrics::new());
        let rxs = batcher.submit((0..5).map(|i| patch(i as f32))).await.unwrap();
        for (i, rx) in rxs.into_iter().enumerate() {
            assert_eq!(values(rx).await.unwrap(), vec![i as f32; 4]);
        }
        let runs = model.runs.lock().unwrap().clone();
        assert_eq!(runs.len(), 5);
        assert!(!runs[..4].iter().any(|&alone| alone), "more patches were on their way: {runs:?}");
        assert!(!model.overlapped.load(SeqCst), "no batch ran beside a lone one: {runs:?}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_lone_batch_does_not_run_alone_while_another_request_is_in_progress() {
        // Another client's request is being decoded or tiled: its patches would wait for the whole machine.
        let model = Widening::new(false);
        model.gate.open();
        let in_flight = InFlight::default();
        let batcher = Batcher::spawn("t".into(), model.clone(), config(1, 0, 64), in_flight.clone(), Metrics::new());
        let (_this, _other) = (in_flight.enter(), in_flight.enter());
        let rx = batcher.submit([patch(0.0)]).await.unwrap();
        assert_eq!(values(rx.into_iter().next().unwrap()).await.unwrap(), vec![0.0; 4]);
        drop(_other);
        let rx = batcher.submit([patch(1.0)]).await.unwrap();
        assert_eq!(values(rx.into_iter().next().unwrap()).await.unwrap(), vec![1.0; 4]);
        assert_eq!(*model.runs.lock().unwrap(), vec![false, true], "alone only once its request was the only one");
    }

    #[tokio::test]
    async fn a_panicking_model_fails_its_batch_only() {
        let model = fake(0);
        let batcher = Batcher::spawn("t".into(), model, config(1, 0, 8), InFlight::default(), Metrics::new());
        let bad = batcher.submit([vec![f32::NAN; 12]]).await.unwrap();
        assert!(matches!(values(bad.into_iter().next().unwrap()).await, Err(Error::Internal(_))));
        let good = batcher.submit([patch(7.0)]).await.unwrap();
        assert_eq!(values(good.into_iter().next().unwrap()).await.unwrap(), vec![7.0; 4]);
    }
}
