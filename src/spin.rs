//! A fork-join pool for the steps of one inference: `threads - 1` workers that spin
//! between the steps of a run instead of sleeping, so a step's tasks start on every
//! thread without a wake-up. With rayon, whose idle workers go to sleep, the ~100 short
//! steps of MobileNetV3 barely ran faster on 2 threads than on 1 (5.7 -> 5.4 ms), and
//! this pool took them to 3.9 ms (BENCHMARKS.md). Between runs the workers park.
//!
//! Protocol: [`SpinPool::run`] publishes a job (a task count and a `Fn(task, thread)`) behind
//! an atomic pointer and bumps a generation counter; the caller and the workers claim
//! task indices with `fetch_add` until they run out; the caller waits until every task
//! is done, withdraws the job, then waits until no worker still holds it (a worker
//! announces itself in `holders` *before* it loads the job pointer, so once the pointer
//! is withdrawn and `holders` is zero, no worker can reach the job: it lives on the
//! caller's stack). All of these accesses are `SeqCst`.
//!
//! A task that panics is caught on the thread that ran it; the run finishes the other
//! tasks and then panics on the caller's thread.
//!
//! Every task is told which thread runs it (0 for the caller, `1..threads` for the
//! workers), so a caller can give each thread its own working memory: tasks on one
//! thread run one after another, never beside each other. A run allocates nothing.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::ptr;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering::SeqCst};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long an idle worker spins for the next step before it checks whether the run
/// is over (then it parks until the next run).
const SPIN: Duration = Duration::from_micros(200);

/// One parallel loop: `n` tasks of `f(task, thread)`.
struct Job<'a> {
    f: &'a (dyn Fn(usize, usize) + Sync),
    n: usize,
    next: AtomicUsize,
    done: AtomicUsize,
    panicked: AtomicBool,
}

impl Job<'_> {
    /// Claims and runs tasks until none is left, as thread `thread`.
    fn work(&self, thread: usize) {
        loop {
            let i = self.next.fetch_add(1, SeqCst);
            if i >= self.n {
                return;
            }
            if catch_unwind(AssertUnwindSafe(|| (self.f)(i, thread))).is_err() {
                self.panicked.store(true, SeqCst);
            }
            self.done.fetch_add(1, SeqCst);
        }
    }
}

/// State shared by the caller and the workers.
struct Shared {
    /// The current job (type-erased `*const Job`), or null.
    job: AtomicPtr<()>,
    /// Bumped for every job.
    generation: AtomicU64,
    /// Workers that may be holding the job pointer.
    holders: AtomicUsize,
    /// Inside a run (workers spin) or not (they park).
    running: AtomicBool,
    /// The pool is being dropped.
    stop: AtomicBool,
    /// Workers that have started running [`worker`].
    started: AtomicUsize,
}

/// The pool; see the module docs. Owned by one executor, used by one caller at a time.
pub(crate) struct SpinPool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
}

impl SpinPool {
    /// A pool running on the caller's thread plus `threads - 1` workers.
    pub(crate) fn new(threads: usize) -> std::io::Result<SpinPool> {
        let shared = Arc::new(Shared {
            job: AtomicPtr::new(ptr::null_mut()),
            generation: AtomicU64::new(0),
            holders: AtomicUsize::new(0),
            running: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            started: AtomicUsize::new(0),
        });
        let mut pool = SpinPool {
            shared,
            workers: Vec::new(),
        };
        for i in 1..threads.max(1) {
            let s = Arc::clone(&pool.shared);
            // On error `pool` drops here and stops the workers already started.
            let h = std::thread::Builder::new()
                .name(format!("edgelpr-{i}"))
                .spawn(move || worker(&s, i))?;
            pool.workers.push(h);
        }
        // Wait until every worker runs: a thread's start-up (the runtime's per-thread
        // set-up allocates) then happens here, not during the first inferences.
        while pool.shared.started.load(SeqCst) < pool.workers.len() {
            std::thread::yield_now();
        }
        Ok(pool)
    }

    /// Threads that run tasks (the caller's included).
    pub(crate) fn threads(&self) -> usize {
        self.workers.len() + 1
    }

    /// Runs `body` as one inference: workers spin between the parallel loops it starts
    /// with [`SpinPool::run`], and park again when it returns.
    pub(crate) fn session<R>(&self, body: impl FnOnce() -> R) -> R {
        self.shared.running.store(true, SeqCst);
        for w in &self.workers {
            w.thread().unpark();
        }
        /// Ends the session even if `body` panics.
        struct End<'a>(&'a Shared);
        impl Drop for End<'_> {
            fn drop(&mut self) {
                self.0.running.store(false, SeqCst);
            }
        }
        let _end = End(&self.shared);
        body()
    }

    /// Runs `f(0) .. f(n - 1)` on the pool's threads and returns when all are done.
    /// Panics (on the caller's thread) if a task panicked.
    pub(crate) fn run(&self, n: usize, f: &(dyn Fn(usize) + Sync)) {
        self.run_on(n, &|i, _| f(i))
    }

    /// [`SpinPool::run`] with `f(task, thread)`: `thread`, below the thread count the
    /// pool was made with, is the thread running the task (0 for the caller's).
    pub(crate) fn run_on(&self, n: usize, f: &(dyn Fn(usize, usize) + Sync)) {
        if n == 0 {
            return;
        }
        if n == 1 || self.workers.is_empty() {
            (0..n).for_each(|i| f(i, 0));
            return;
        }
        let job = Job {
            f,
            n,
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
        };
        let s = &*self.shared;
        if !s.running.load(SeqCst) {
            // Called outside a session: wake the workers for this loop.
            for w in &self.workers {
                w.thread().unpark();
            }
        }
        s.job.store(&job as *const Job as *mut (), SeqCst);
        s.generation.fetch_add(1, SeqCst);
        job.work(0);
        while job.done.load(SeqCst) < n {
            std::hint::spin_loop();
        }
        s.job.store(ptr::null_mut(), SeqCst);
        while s.holders.load(SeqCst) != 0 {
            std::hint::spin_loop();
        }
        // No worker can reach `job` from here on (module docs).
        assert!(!job.panicked.load(SeqCst), "a parallel task panicked");
    }
}

impl Drop for SpinPool {
    fn drop(&mut self) {
        self.shared.stop.store(true, SeqCst);
        for w in &self.workers {
            w.thread().unpark();
        }
        for w in self.workers.drain(..) {
            // A worker only ends by seeing `stop`; a join error would mean it
            // panicked outside a task, which `Job::work` does not allow.
            let _ = w.join();
        }
    }
}

/// Worker `id` (its thread index for tasks): spin for new jobs while a run is on, park
/// otherwise.
fn worker(s: &Shared, id: usize) {
    s.started.fetch_add(1, SeqCst);
    let mut seen = s.generation.load(SeqCst);
    let mut idle_since = Instant::now();
    loop {
        if s.stop.load(SeqCst) {
            return;
        }
        let g = s.generation.load(SeqCst);
        if g == seen {
            if idle_since.elapsed() < SPIN {
                std::hint::spin_loop();
            } else if s.running.load(SeqCst) {
                // A long step on the caller's thread: keep waiting, a little more
                // politely.
                std::thread::yield_now();
            } else {
                std::thread::park_timeout(Duration::from_millis(100));
                idle_since = Instant::now();
            }
            continue;
        }
        seen = g;
        s.holders.fetch_add(1, SeqCst);
        let p = s.job.load(SeqCst) as *const Job;
        if !p.is_null() {
            // SAFETY: the caller withdraws the job and then waits for `holders` to
            // reach zero before the job goes out of scope, and this worker announced
            // itself in `holders` before loading the pointer (module docs), so the
            // job is alive until the `fetch_sub` below.
            unsafe { (*p).work(id) };
        }
        s.holders.fetch_sub(1, SeqCst);
        idle_since = Instant::now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU32;

    #[test]
    fn every_task_runs_once_across_many_loops() {
        for threads in [1, 2, 3, 5] {
            let pool = SpinPool::new(threads).unwrap();
            assert_eq!(pool.threads(), threads);
            pool.session(|| {
                for round in 0..2000usize {
                    let n = round % 17;
                    let hits: Vec<AtomicU32> = (0..n).map(|_| AtomicU32::new(0)).collect();
                    pool.run(n, &|i| {
                        hits[i].fetch_add(1, SeqCst);
                    });
                    assert!(hits.iter().all(|h| h.load(SeqCst) == 1), "round {round}");
                }
            });
            // Outside a session too (workers parked).
            let sum = AtomicUsize::new(0);
            pool.run(100, &|i| {
                sum.fetch_add(i, SeqCst);
            });
            assert_eq!(sum.load(SeqCst), 4950);
        }
    }

    /// Tasks learn their thread; no two tasks run on the same thread at once.
    #[test]
    fn each_thread_runs_its_tasks_one_at_a_time() {
        let pool = SpinPool::new(3).unwrap();
        let busy: Vec<AtomicBool> = (0..3).map(|_| AtomicBool::new(false)).collect();
        let used: Vec<AtomicU32> = (0..3).map(|_| AtomicU32::new(0)).collect();
        pool.session(|| {
            for _ in 0..200 {
                pool.run_on(12, &|_, t| {
                    assert!(!busy[t].swap(true, SeqCst), "thread {t} runs two tasks");
                    used[t].fetch_add(1, SeqCst);
                    std::hint::spin_loop();
                    busy[t].store(false, SeqCst);
                });
            }
        });
        assert_eq!(used.iter().map(|u| u.load(SeqCst)).sum::<u32>(), 2400);
        // The caller always takes part (it claims tasks as soon as the job is out).
        assert!(used[0].load(SeqCst) > 0);
    }

    #[test]
    fn a_panicking_task_panics_the_caller_after_the_others_ran() {
        let pool = SpinPool::new(2).unwrap();
        let ran = AtomicUsize::new(0);
        let r = catch_unwind(AssertUnwindSafe(|| {
            pool.run(8, &|i| {
                ran.fetch_add(1, SeqCst);
                assert_ne!(i, 3, "task 3 fails");
            })
        }));
        assert!(r.is_err());
        assert_eq!(ran.load(SeqCst), 8);
        // The pool still works.
        let n = AtomicUsize::new(0);
        pool.run(5, &|_| {
            n.fetch_add(1, SeqCst);
        });
        assert_eq!(n.load(SeqCst), 5);
    }
}
