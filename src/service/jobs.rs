//! The CPU job slots, shared fairly between tenants.
//!
//! A fixed number of slots (one a core by default) bound the CPU-heavy jobs
//! running at once. When all are taken, jobs wait in one queue per tenant,
//! and a slot that frees goes to the tenants in turn (round robin), so one
//! tenant's flood of frames waits behind its own jobs only: another
//! tenant's next frame gets the next slot but at most one. Each tenant may
//! have at most `per_tenant` jobs waiting; past that its requests get 503.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use tokio::sync::oneshot;

/// Fair job slots.
#[derive(Debug)]
pub(crate) struct FairPool {
    state: Mutex<PoolState>,
    per_tenant: usize,
}

#[derive(Debug)]
struct PoolState {
    free: usize,
    /// Waiters by tenant, oldest first.
    queues: HashMap<Arc<str>, VecDeque<oneshot::Sender<()>>>,
    /// Tenants with waiters, in the order their turn comes.
    turn: VecDeque<Arc<str>>,
}

/// A held slot; dropping it gives it to the next tenant's job.
#[derive(Debug)]
pub(crate) struct Slot(Arc<FairPool>);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.release();
    }
}

/// Cancels a wait: a slot handed over after the waiter gave up is passed on.
struct Waiter {
    rx: oneshot::Receiver<()>,
    pool: Arc<FairPool>,
}

impl Drop for Waiter {
    fn drop(&mut self) {
        if self.rx.try_recv().is_ok() {
            self.pool.release();
        }
    }
}

impl FairPool {
    /// `slots` slots; at most `per_tenant` jobs of one tenant wait.
    pub(crate) fn new(slots: usize, per_tenant: usize) -> Arc<FairPool> {
        Arc::new(FairPool {
            state: Mutex::new(PoolState {
                free: slots.max(1),
                queues: HashMap::new(),
                turn: VecDeque::new(),
            }),
            per_tenant,
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, PoolState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits for a slot for a job of `tenant`.
    ///
    /// # Errors
    /// The number of jobs `tenant` already has waiting, when that is the
    /// limit.
    pub(crate) async fn acquire(self: &Arc<Self>, tenant: &Arc<str>) -> Result<Slot, usize> {
        if self.per_tenant == 0 {
            // no queue at all: every job is refused (a service kept to its cached answers)
            return Err(0);
        }
        let rx = {
            let mut g = self.lock();
            // a free slot means nobody alive is waiting: release hands slots
            // to waiters directly
            if g.free > 0 {
                g.free -= 1;
                return Ok(Slot(self.clone()));
            }
            let queued = {
                let q = g.queues.entry(tenant.clone()).or_default();
                q.retain(|s| !s.is_closed());
                q.len()
            };
            if queued >= self.per_tenant {
                return Err(queued);
            }
            let (tx, rx) = oneshot::channel();
            if let Some(q) = g.queues.get_mut(tenant) {
                q.push_back(tx);
            }
            if !g.turn.contains(tenant) {
                g.turn.push_back(tenant.clone());
            }
            rx
        };
        let mut w = Waiter {
            rx,
            pool: self.clone(),
        };
        match (&mut w.rx).await {
            Ok(()) => Ok(Slot(self.clone())),
            // the pool holds every sender for as long as it lives
            Err(_) => Err(0),
        }
    }

    /// Hands a slot to the next tenant's oldest live waiter, or frees it.
    fn release(&self) {
        let mut g = self.lock();
        while let Some(tenant) = g.turn.pop_front() {
            let Some(q) = g.queues.get_mut(&tenant) else {
                continue;
            };
            let mut handed = false;
            while let Some(tx) = q.pop_front() {
                if tx.send(()).is_ok() {
                    handed = true;
                    break;
                }
            }
            if q.is_empty() {
                g.queues.remove(&tenant);
            } else {
                g.turn.push_back(tenant);
            }
            if handed {
                return;
            }
        }
        g.free += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_flooding_tenant_waits_behind_its_own_jobs() {
        let pool = FairPool::new(1, 100);
        let (a, b): (Arc<str>, Arc<str>) = ("a".into(), "b".into());
        let first = pool.acquire(&a).await.unwrap();
        let order = Arc::new(Mutex::new(Vec::new()));
        let mut tasks = Vec::new();
        for (i, t) in [&a, &a, &a, &b].into_iter().enumerate() {
            let (p, t, o) = (pool.clone(), t.clone(), order.clone());
            tasks.push(tokio::spawn(async move {
                let _s = p.acquire(&t).await.unwrap();
                o.lock().unwrap().push(i);
                tokio::task::yield_now().await;
            }));
            tokio::task::yield_now().await;
        }
        drop(first);
        for t in tasks {
            t.await.unwrap();
        }
        // b's job, queued last, runs second: a, b, a, a
        assert_eq!(*order.lock().unwrap(), vec![0, 3, 1, 2]);
    }

    #[tokio::test]
    async fn per_tenant_bound_and_cancelled_waits_pass_their_slot_on() {
        let pool = FairPool::new(1, 1);
        let a: Arc<str> = "a".into();
        let held = pool.acquire(&a).await.unwrap();
        let waiting = {
            let (p, t) = (pool.clone(), a.clone());
            tokio::spawn(async move { p.acquire(&t).await.map(|_| ()) })
        };
        tokio::task::yield_now().await;
        assert_eq!(pool.acquire(&a).await.err(), Some(1), "a's queue is full");
        waiting.abort();
        let _ = waiting.await;
        drop(held);
        // the cancelled waiter did not keep the slot
        let again = tokio::time::timeout(std::time::Duration::from_secs(1), pool.acquire(&a)).await;
        assert!(again.is_ok_and(|s| s.is_ok()));
    }
}
