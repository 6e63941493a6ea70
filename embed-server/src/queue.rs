//! The request queue and the single inference thread.
//!
//! Items wait in one queue; the inference thread takes as many as fit the
//! batch budget (items and padded cost: a batch costs its number of items
//! times its costliest item, as rows are padded to the longest), runs them,
//! and answers each item on
//! its own channel. While a batch runs, new items accumulate, so the next
//! batch is ready the moment the model is free — no linger timer. Items
//! whose caller has gone (dropped receiver) or whose deadline has passed are
//! skipped before they cost anything.
//!
//! Admission is separate: a permit per queued item (`try_admit`), so a full
//! server answers 429 at once instead of queueing without bound.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Instant;

use tokio::sync::{OwnedSemaphorePermit, Semaphore, oneshot};

/// Why an item got no result from the model.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum QueueError {
    #[error("the server is at capacity ({capacity} queued items); retry later")]
    Full { capacity: usize },
    #[error(
        "{items} items can never fit: this server admits at most {capacity} at once (--max-queued-items; GET /info lists the limits); send smaller requests"
    )]
    NeverFits { items: usize, capacity: usize },
    #[error(
        "an item needs an estimated {cost} bytes of working memory, more than this server's batch budget of {budget} bytes (--max-batch-memory; GET /info lists the limits); send a smaller image or prompt"
    )]
    TooCostly { cost: usize, budget: usize },
    #[error("the request's deadline passed while it waited")]
    DeadlineExceeded,
    #[error("the server is shutting down")]
    ShuttingDown,
}

/// Budget of one batch.
#[derive(Debug, Clone, Copy)]
pub struct BatchLimits {
    pub max_items: usize,
    /// Most padded cost of a batch: its items times its costliest item's
    /// cost (the service's costs are activation bytes). An item costlier
    /// than this alone is refused ([`QueueError::TooCostly`]).
    pub max_cost: usize,
}

impl BatchLimits {
    /// The padded cost of `items` items whose costliest costs `largest`:
    /// a batch runs padded to its longest item.
    pub fn padded(items: usize, largest: usize) -> usize {
        items.saturating_mul(largest)
    }

    /// Whether an item of `cost` joins a batch of `items` whose costliest
    /// costs `largest` (the first item always does).
    fn admits(&self, items: usize, largest: usize, cost: usize) -> bool {
        items == 0
            || (items < self.max_items
                && Self::padded(items + 1, largest.max(cost)) <= self.max_cost)
    }
}

/// One item's answer, with where its time went.
#[derive(Debug, Clone, PartialEq)]
pub struct Done<O> {
    pub output: O,
    /// From `push` until its batch started.
    pub queued: std::time::Duration,
    /// The whole batch's run time.
    pub inference: std::time::Duration,
}

/// What each item's receiver gets.
pub type Reply<O> = Result<Done<O>, QueueError>;

struct Entry<I, O> {
    input: I,
    cost: usize,
    enqueued: Instant,
    deadline: Instant,
    respond: oneshot::Sender<Reply<O>>,
    // Held until the item leaves the queue, so admission counts it.
    _permit: OwnedSemaphorePermit,
}

struct Shared<I, O> {
    pending: Mutex<State<I, O>>,
    wake: Condvar,
}

struct State<I, O> {
    entries: VecDeque<Entry<I, O>>,
    closed: bool,
}

/// The producer side: admits and enqueues items.
pub struct Queue<I, O> {
    shared: Arc<Shared<I, O>>,
    permits: Arc<Semaphore>,
    capacity: usize,
    max_cost: usize,
}

impl<I, O> Clone for Queue<I, O> {
    fn clone(&self) -> Self {
        Self {
            shared: self.shared.clone(),
            permits: self.permits.clone(),
            capacity: self.capacity,
            max_cost: self.max_cost,
        }
    }
}

/// Permits for `n` items, taken before any work is done for them and held
/// until the items leave the queue (or their work is abandoned), so
/// admission bounds what preprocessing holds as well as what is queued.
pub struct Admission(OwnedSemaphorePermit);

impl Admission {
    /// Takes one item's permit out, for the job that prepares that item.
    pub fn split_one(&mut self) -> Option<Admission> {
        self.0.split(1).map(Admission)
    }

    /// Puts a split-off permit back.
    pub fn merge(&mut self, other: Admission) {
        self.0.merge(other.0);
    }
}

/// Statistics of one batch, for metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchStats {
    pub items: usize,
    /// Padded cost ([`BatchLimits::padded`]).
    pub cost: usize,
    pub seconds: f64,
}

impl<I: Send + 'static, O: Send + 'static> Queue<I, O> {
    /// Starts the inference thread. `run` gets each batch's inputs and must
    /// return one result per input, in order; `on_batch` sees each batch's
    /// statistics.
    pub fn start<F, S>(
        capacity: usize,
        limits: BatchLimits,
        mut run: F,
        mut on_batch: S,
    ) -> std::io::Result<(Self, std::thread::JoinHandle<()>)>
    where
        F: FnMut(Vec<I>) -> Vec<O> + Send + 'static,
        S: FnMut(BatchStats) + Send + 'static,
    {
        let shared = Arc::new(Shared {
            pending: Mutex::new(State {
                entries: VecDeque::new(),
                closed: false,
            }),
            wake: Condvar::new(),
        });
        let worker_shared = shared.clone();
        let handle = std::thread::Builder::new()
            .name("inference".into())
            .spawn(move || {
                while let Some(batch) = next_batch(&worker_shared, limits) {
                    on_batch(run_entries(batch, &mut run));
                }
            })?;
        Ok((
            Self {
                shared,
                permits: Arc::new(Semaphore::new(capacity)),
                capacity,
                max_cost: limits.max_cost,
            },
            handle,
        ))
    }

    /// Reserves room for `n` items or says the server is full.
    pub fn try_admit(&self, n: usize) -> Result<Admission, QueueError> {
        if n > self.capacity {
            return Err(QueueError::NeverFits {
                items: n,
                capacity: self.capacity,
            });
        }
        let full = QueueError::Full {
            capacity: self.capacity,
        };
        let n = u32::try_from(n).map_err(|_| full.clone())?;
        self.permits
            .clone()
            .try_acquire_many_owned(n)
            .map(Admission)
            .map_err(|_| full)
    }

    /// Items admitted and not yet taken by the inference thread.
    pub fn len(&self) -> usize {
        self.shared
            .pending
            .lock()
            .map(|s| s.entries.len())
            .unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Enqueues admitted items; each answer arrives on its receiver. An item
    /// that costs more than a whole batch may is answered
    /// [`QueueError::TooCostly`] at once.
    pub fn push(
        &self,
        mut admission: Admission,
        items: Vec<(I, usize)>,
        deadline: Instant,
    ) -> Vec<oneshot::Receiver<Reply<O>>> {
        let mut receivers = Vec::with_capacity(items.len());
        let enqueued = Instant::now();
        let mut state = match self.shared.pending.lock() {
            Ok(s) => s,
            Err(poisoned) => poisoned.into_inner(),
        };
        for (input, cost) in items {
            let (tx, rx) = oneshot::channel();
            let permit = admission.0.split(1);
            match permit {
                Some(_) if cost > self.max_cost => {
                    let _ = tx.send(Err(QueueError::TooCostly {
                        cost,
                        budget: self.max_cost,
                    }));
                }
                Some(permit) if !state.closed => state.entries.push_back(Entry {
                    input,
                    cost,
                    enqueued,
                    deadline,
                    respond: tx,
                    _permit: permit,
                }),
                _ => {
                    let _ = tx.send(Err(QueueError::ShuttingDown));
                }
            }
            receivers.push(rx);
        }
        drop(state);
        self.shared.wake.notify_one();
        receivers
    }

    /// Takes the queued items `eligible` accepts (oldest first, as many as
    /// `limits` allow), runs them with `run` on the calling thread and
    /// answers each; the others stay queued in order. The inference thread
    /// calls it between the steps of a long batch, so that quick items need
    /// not wait for all of it. `None` when nothing was taken.
    pub fn run_now(
        &self,
        limits: BatchLimits,
        eligible: impl Fn(&I) -> bool,
        run: impl FnOnce(Vec<I>) -> Vec<O>,
    ) -> Option<BatchStats> {
        let batch = {
            let mut state = match self.shared.pending.lock() {
                Ok(s) => s,
                Err(poisoned) => poisoned.into_inner(),
            };
            take_eligible(&mut state.entries, limits, eligible)
        };
        (!batch.is_empty()).then(|| run_entries(batch, run))
    }

    /// Stops accepting; the inference thread finishes what is queued, then exits.
    pub fn close(&self) {
        if let Ok(mut s) = self.shared.pending.lock() {
            s.closed = true;
        }
        self.shared.wake.notify_all();
    }
}

/// Runs `batch` and answers each of its items.
fn run_entries<I, O>(batch: Vec<Entry<I, O>>, run: impl FnOnce(Vec<I>) -> Vec<O>) -> BatchStats {
    let started = Instant::now();
    let largest = batch.iter().map(|e| e.cost).max().unwrap_or(0);
    let cost = BatchLimits::padded(batch.len(), largest);
    let (inputs, replies): (Vec<I>, Vec<_>) = batch
        .into_iter()
        .map(|e| (e.input, (e.respond, started - e.enqueued)))
        .unzip();
    let items = inputs.len();
    let outputs = run(inputs);
    let inference = started.elapsed();
    for ((reply, queued), output) in replies.into_iter().zip(outputs) {
        // A caller that left just drops its answer.
        let _ = reply.send(Ok(Done {
            output,
            queued,
            inference,
        }));
    }
    BatchStats {
        items,
        cost,
        seconds: inference.as_secs_f64(),
    }
}

/// The oldest live entries `eligible` accepts that fit one batch, taken
/// out of `entries` (abandoned ones dropped, expired eligible ones
/// answered); the rest keep their order.
fn take_eligible<I, O>(
    entries: &mut VecDeque<Entry<I, O>>,
    limits: BatchLimits,
    eligible: impl Fn(&I) -> bool,
) -> Vec<Entry<I, O>> {
    // Asked between every step of a generation: most of the time nothing
    // is eligible, and then the queue is left as it is.
    if !entries.iter().any(|e| eligible(&e.input)) {
        return Vec::new();
    }
    let now = Instant::now();
    let mut batch = Vec::new();
    let mut largest = 0;
    let mut full = false;
    let mut kept = VecDeque::with_capacity(entries.len());
    while let Some(e) = entries.pop_front() {
        if e.respond.is_closed() {
            continue;
        }
        if full || !eligible(&e.input) {
            kept.push_back(e);
        } else if e.deadline <= now {
            let _ = e.respond.send(Err(QueueError::DeadlineExceeded));
        } else if limits.admits(batch.len(), largest, e.cost) {
            largest = largest.max(e.cost);
            batch.push(e);
        } else {
            full = true;
            kept.push_back(e);
        }
    }
    *entries = kept;
    batch
}

/// Waits for work and takes the next batch; `None` once closed and drained.
fn next_batch<I, O>(shared: &Shared<I, O>, limits: BatchLimits) -> Option<Vec<Entry<I, O>>> {
    let mut state = match shared.pending.lock() {
        Ok(s) => s,
        Err(poisoned) => poisoned.into_inner(),
    };
    loop {
        let now = Instant::now();
        let mut batch = Vec::new();
        let mut largest = 0;
        while let Some(front) = state.entries.front() {
            if front.respond.is_closed() {
                state.entries.pop_front();
                continue;
            }
            if front.deadline <= now {
                if let Some(e) = state.entries.pop_front() {
                    let _ = e.respond.send(Err(QueueError::DeadlineExceeded));
                }
                continue;
            }
            if !limits.admits(batch.len(), largest, front.cost) {
                break;
            }
            if let Some(e) = state.entries.pop_front() {
                largest = largest.max(e.cost);
                batch.push(e);
            }
        }
        if !batch.is_empty() {
            return Some(batch);
        }
        if state.closed {
            return None;
        }
        state = match shared.wake.wait(state) {
            Ok(s) => s,
            Err(poisoned) => poisoned.into_inner(),
        };
    }
}

#[cfg(test)]
mod tests {
    use std::sync::mpsc;
    use std::time::Duration;

    use super::*;

    fn limits(max_items: usize) -> BatchLimits {
        BatchLimits {
            max_items,
            max_cost: usize::MAX,
        }
    }

    #[tokio::test]
    async fn answers_in_order_and_batches_while_busy() {
        let (stats_tx, stats_rx) = mpsc::channel();
        let (q, _h) = Queue::start(
            100,
            limits(8),
            |xs: Vec<u32>| {
                std::thread::sleep(Duration::from_millis(30));
                xs.into_iter().map(|x| x * 2).collect()
            },
            move |s| stats_tx.send(s.items).unwrap(),
        )
        .unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        let first = q.push(q.try_admit(1).unwrap(), vec![(1, 1)], deadline);
        tokio::time::sleep(Duration::from_millis(5)).await;
        // While the first batch runs, these pile up and form one batch.
        let rest = q.push(
            q.try_admit(5).unwrap(),
            (2..7).map(|x| (x, 1)).collect(),
            deadline,
        );
        assert_eq!(
            first
                .into_iter()
                .next()
                .unwrap()
                .await
                .unwrap()
                .unwrap()
                .output,
            2
        );
        let mut got = Vec::new();
        for rx in rest {
            got.push(rx.await.unwrap().unwrap().output);
        }
        assert_eq!(got, vec![4, 6, 8, 10, 12]);
        assert_eq!(stats_rx.recv().unwrap(), 1);
        assert_eq!(stats_rx.recv().unwrap(), 5);
    }

    #[tokio::test]
    async fn full_queue_refuses_and_frees_permits_when_done() {
        let (q, _h) = Queue::start(2, limits(8), |xs: Vec<u32>| xs, |_| {}).unwrap();
        let admitted = q.try_admit(2).unwrap();
        assert_eq!(q.try_admit(1).err(), Some(QueueError::Full { capacity: 2 }));
        assert_eq!(
            q.try_admit(3).err(),
            Some(QueueError::NeverFits {
                items: 3,
                capacity: 2
            }),
            "a request larger than the whole queue is not a retryable 429"
        );
        let rx = q.push(
            admitted,
            vec![(1, 1), (2, 1)],
            Instant::now() + Duration::from_secs(5),
        );
        for r in rx {
            r.await.unwrap().unwrap();
        }
        assert!(
            q.try_admit(2).is_ok(),
            "permits return once items leave the queue"
        );
    }

    #[tokio::test]
    async fn expired_and_abandoned_items_never_reach_the_model() {
        let (seen_tx, seen_rx) = mpsc::channel();
        let (q, _h) = Queue::start(
            10,
            limits(8),
            move |xs: Vec<u32>| {
                seen_tx.send(xs.clone()).unwrap();
                std::thread::sleep(Duration::from_millis(50));
                xs
            },
            |_| {},
        )
        .unwrap();
        let far = Instant::now() + Duration::from_secs(10);
        let blocker = q.push(q.try_admit(1).unwrap(), vec![(0, 1)], far);
        tokio::time::sleep(Duration::from_millis(10)).await;
        let expired = q.push(
            q.try_admit(1).unwrap(),
            vec![(1, 1)],
            Instant::now() + Duration::from_millis(1),
        );
        let abandoned = q.push(q.try_admit(1).unwrap(), vec![(2, 1)], far);
        drop(abandoned);
        let kept = q.push(q.try_admit(1).unwrap(), vec![(3, 1)], far);
        for rx in blocker {
            rx.await.unwrap().unwrap();
        }
        assert_eq!(
            expired.into_iter().next().unwrap().await.unwrap(),
            Err(QueueError::DeadlineExceeded)
        );
        let kept = kept.into_iter().next().unwrap().await.unwrap().unwrap();
        assert_eq!(kept.output, 3);
        assert!(
            kept.queued >= Duration::from_millis(20),
            "it waited for the blocker's batch: {:?}",
            kept.queued
        );
        assert!(kept.inference >= Duration::from_millis(50));
        assert_eq!(seen_rx.recv().unwrap(), vec![0]);
        assert_eq!(
            seen_rx.recv().unwrap(),
            vec![3],
            "items 1 and 2 were skipped"
        );
    }

    #[tokio::test]
    async fn run_now_serves_eligible_items_while_the_thread_is_busy() {
        let (q, _h) = Queue::start(
            10,
            limits(8),
            |xs: Vec<u32>| {
                std::thread::sleep(Duration::from_millis(200));
                xs.into_iter().map(|x| x * 2).collect()
            },
            |_| {},
        )
        .unwrap();
        let far = Instant::now() + Duration::from_secs(10);
        let blocker = q.push(q.try_admit(1).unwrap(), vec![(0, 1)], far);
        tokio::time::sleep(Duration::from_millis(20)).await;
        let rest = q.push(
            q.try_admit(4).unwrap(),
            vec![(2, 1), (3, 1), (4, 1), (5, 1)],
            far,
        );
        let started = Instant::now();
        let stats = q
            .run_now(
                limits(8),
                |x| x % 2 == 1,
                |xs| xs.iter().map(|x| x * 10).collect(),
            )
            .unwrap();
        assert_eq!(stats.items, 2);
        let mut rest = rest.into_iter();
        let (two, three, four, five) = (
            rest.next().unwrap(),
            rest.next().unwrap(),
            rest.next().unwrap(),
            rest.next().unwrap(),
        );
        assert_eq!(three.await.unwrap().unwrap().output, 30);
        assert_eq!(five.await.unwrap().unwrap().output, 50);
        assert!(
            started.elapsed() < Duration::from_millis(100),
            "the odd items did not wait for the busy thread"
        );
        assert!(
            q.run_now(limits(8), |x| x % 2 == 1, |xs| xs).is_none(),
            "nothing eligible is left"
        );
        assert_eq!(
            two.await.unwrap().unwrap().output,
            4,
            "the others keep their turn"
        );
        assert_eq!(four.await.unwrap().unwrap().output, 8);
        for rx in blocker {
            rx.await.unwrap().unwrap();
        }
    }

    #[tokio::test]
    async fn cost_budget_splits_batches_and_close_drains() {
        let (stats_tx, stats_rx) = mpsc::channel();
        let (q, handle) = Queue::start(
            10,
            BatchLimits {
                max_items: 10,
                max_cost: 10,
            },
            |xs: Vec<u32>| xs,
            move |s| stats_tx.send((s.items, s.cost)).unwrap(),
        )
        .unwrap();
        let rx = q.push(
            q.try_admit(3).unwrap(),
            vec![(1, 6), (2, 6), (3, 3)],
            Instant::now() + Duration::from_secs(5),
        );
        q.close();
        for r in rx {
            r.await.unwrap().unwrap();
        }
        handle.join().unwrap();
        let batches: Vec<_> = stats_rx.try_iter().collect();
        assert_eq!(batches.iter().map(|b| b.0).sum::<usize>(), 3);
        assert!(batches.iter().all(|b| b.1 <= 10), "{batches:?}");
        // Padded: 6 and 3 together cost 2 x 6 = 12, so no batch pairs them.
        assert_eq!(batches.len(), 3, "{batches:?}");
    }

    #[tokio::test]
    async fn an_item_over_the_budget_is_refused_and_the_rest_run() {
        let (q, _h) = Queue::start(
            10,
            BatchLimits {
                max_items: 10,
                max_cost: 10,
            },
            |xs: Vec<u32>| xs,
            |_| {},
        )
        .unwrap();
        let rx = q.push(
            q.try_admit(3).unwrap(),
            vec![(1, 5), (2, 11), (3, 5)],
            Instant::now() + Duration::from_secs(5),
        );
        let mut got = Vec::new();
        for r in rx {
            got.push(r.await.unwrap().map(|d| d.output));
        }
        assert_eq!(
            got,
            vec![
                Ok(1),
                Err(QueueError::TooCostly {
                    cost: 11,
                    budget: 10
                }),
                Ok(3)
            ]
        );
        assert!(
            q.try_admit(10).is_ok(),
            "the refused item's permit came back"
        );
    }
}
