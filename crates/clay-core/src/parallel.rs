//! The stack's fork–join: per-pin work of a stage split over a few threads by blocks of rows.
//!
//! A large array's stages spend their tick on per-pin loops whose pins are independent. Those
//! stages keep their state in blocks of consecutive rows ([`row_blocks`]: a fixed split that
//! depends on the array only, never on the thread count) and hand the blocks to
//! [`ForkJoin::for_each_mut`]: the calling thread and the workers claim blocks one at a time
//! until none is left. Each block is computed the same way whichever thread runs it, so results
//! are bit-identical for any number of threads.
//!
//! Made for a real-time tick: the workers are started once, a fork–join allocates nothing and
//! takes no lock (it publishes the job with atomics, wakes parked workers with
//! [`std::thread::Thread::unpark`] and waits for the blocks under way by spinning), a worker
//! slow to wake only takes fewer blocks, and a worker spins for [`WORKER_SPIN`] after each job
//! before it parks, so that the forks of one tick's stages find it awake. A worker that cannot be started leaves the pool with fewer threads (one thread:
//! everything on the caller).

use std::marker::PhantomData;
use std::ops::Range;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

/// Arrays of at least this many pins keep their per-pin state in several blocks of rows and
/// run them on several threads; smaller ones on the calling thread (a fork–join costs a few
/// microseconds, a pin's estimators some tens of nanoseconds).
pub const PARALLEL_MIN_PINS: usize = 2048;

/// Blocks a large array is split into: a multiple of the common thread counts (1, 2, 4, 8), so
/// that each thread gets as many equal blocks.
pub const BLOCKS: usize = 8;

/// How long a worker spins for the next job after finishing one before it parks: longer than
/// the gap between two stages' forks in one tick, much shorter than a tick.
pub const WORKER_SPIN: Duration = Duration::from_micros(60);

/// The pins (row-major ranges) of the blocks of consecutive rows a `rows × cols` array is
/// split into: one block under [`PARALLEL_MIN_PINS`], else [`BLOCKS`] (at most one per row),
/// as even as the rows allow.
pub fn row_blocks(rows: usize, cols: usize) -> Vec<Range<usize>> {
    let blocks = if rows * cols >= PARALLEL_MIN_PINS {
        BLOCKS.min(rows).max(1)
    } else {
        1
    };
    (0..blocks)
        .map(|b| (b * rows / blocks) * cols..((b + 1) * rows / blocks) * cols)
        .collect()
}

/// The threads the stack of a `rows × cols` array uses by default: the machine's cores for an
/// array split into blocks ([`row_blocks`]), else one.
pub fn default_threads(rows: usize, cols: usize) -> usize {
    if rows * cols >= PARALLEL_MIN_PINS {
        thread::available_parallelism().map_or(1, |n| n.get()).min(BLOCKS)
    } else {
        1
    }
}

/// One fork's job, on the caller's stack: `work(k)` does item `k`, and the count of items done.
struct Job<'a> {
    work: &'a (dyn Fn(usize) + Sync),
    done: AtomicUsize,
    panicked: AtomicBool,
}

impl Job<'_> {
    /// Do item `k` and count it done, even if it panicked (the caller panics in turn after the
    /// join), so that the join always ends. The panic's payload is forgotten, not dropped: a
    /// payload whose drop panicked would unwind out of here with the item not counted.
    fn run(&self, k: usize) {
        if let Err(payload) = catch_unwind(AssertUnwindSafe(|| (self.work)(k))) {
            std::mem::forget(payload);
            self.panicked.store(true, Ordering::Relaxed);
        }
        self.done.fetch_add(1, Ordering::Release);
    }
}

/// Most items one fork shares out (`Shared::claims` keeps the count in 16 bits); a fork of more
/// runs on its caller alone.
const MAX_ITEMS: usize = 0xFFFF;

/// The parts of the claims word.
fn claims_word(fork: u64, items: usize, next: usize) -> u64 {
    (fork << 32) | ((items as u64) << 16) | next as u64
}

/// `(items, next)` of a claims word.
fn items_and_next(word: u64) -> (usize, usize) {
    (((word >> 16) & 0xFFFF) as usize, (word & 0xFFFF) as usize)
}

/// Claim the next item of the fork under way: its index, or `None` when every item is taken.
/// The fork's number in the word makes a claim on a word of an earlier fork fail.
fn claim(claims: &AtomicU64) -> Option<usize> {
    let mut word = claims.load(Ordering::Acquire);
    loop {
        let (items, next) = items_and_next(word);
        if next >= items {
            return None;
        }
        match claims.compare_exchange_weak(word, word + 1, Ordering::AcqRel, Ordering::Acquire) {
            Ok(_) => return Some(next),
            Err(now) => word = now,
        }
    }
}

/// What the caller and the workers share.
struct Shared {
    /// The job of the latest fork. A worker reads it only once it has claimed an item of that
    /// fork, and the fork's caller keeps the job alive until every item is done: so no worker
    /// ever reads a job that has left its caller's stack.
    job: AtomicPtr<Job<'static>>,
    /// The fork under way and its items: `fork << 32 | items << 16 | next unclaimed item`.
    claims: AtomicU64,
    /// Whether a fork is under way: a fork from inside an item, or from a second thread, runs
    /// on its caller alone.
    busy: AtomicBool,
    /// Set on drop: the workers return.
    stop: AtomicBool,
}

/// A fixed set of worker threads and the calling thread, sharing the items of a job.
pub struct ForkJoin {
    shared: Option<Arc<Shared>>,
    workers: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for ForkJoin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ForkJoin").field("threads", &self.threads()).finish()
    }
}

impl Default for ForkJoin {
    fn default() -> Self {
        Self::serial()
    }
}

impl ForkJoin {
    /// Everything on the calling thread.
    pub const fn serial() -> Self {
        Self {
            shared: None,
            workers: Vec::new(),
        }
    }

    /// The calling thread and `threads − 1` workers (fewer if the system will not start them;
    /// `threads ≤ 1` is [`ForkJoin::serial`]).
    pub fn new(threads: usize) -> Self {
        if threads <= 1 {
            return Self::serial();
        }
        let shared = Arc::new(Shared {
            job: AtomicPtr::new(std::ptr::null_mut()),
            claims: AtomicU64::new(0),
            busy: AtomicBool::new(false),
            stop: AtomicBool::new(false),
        });
        let mut workers = Vec::with_capacity(threads - 1);
        for index in 1..threads {
            let shared = Arc::clone(&shared);
            let spawned = thread::Builder::new()
                .name(format!("clay-stack-{index}"))
                .spawn(move || work(&shared));
            match spawned {
                Ok(handle) => workers.push(handle),
                Err(_) => break,
            }
        }
        if workers.is_empty() {
            return Self::serial();
        }
        Self {
            shared: Some(shared),
            workers,
        }
    }

    /// Threads that run a job, the caller's included.
    pub fn threads(&self) -> usize {
        self.workers.len() + 1
    }

    /// Run `work` on every item and return when all are done. The caller claims items from
    /// the start; a worker joins in as soon as it is awake, so a worker slow to wake delays
    /// nothing but its own part, and the caller waits only for items under way. Allocation-
    /// and lock-free. A fork from inside an item, or while another thread's fork is under way,
    /// runs on its caller alone.
    ///
    /// # Panics
    ///
    /// If `work` panicked on an item (after every item has finished).
    pub fn for_each_mut<T, F>(&self, items: &mut [T], work: F)
    where
        T: Send,
        F: Fn(&mut T) + Sync,
    {
        let shared = self.shared.as_ref().filter(|_| (2..=MAX_ITEMS).contains(&items.len()));
        let Some(shared) = shared.filter(|s| !s.busy.swap(true, Ordering::Acquire)) else {
            items.iter_mut().for_each(work);
            return;
        };
        let count = items.len();
        let base = SendPtr(items.as_mut_ptr());
        let item = move |k: usize| {
            let base = &base;
            // SAFETY: each index is claimed once (`claim`), and `items` stays borrowed mutably
            // until every item is done.
            work(unsafe { &mut *base.0.add(k) });
        };
        let job = Job {
            work: &item,
            done: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
        };
        // Published before the claims that lead a worker to it; it stays on this stack until
        // every item is done (the wait below).
        let address = (&job as *const Job<'_>).cast::<Job<'static>>().cast_mut();
        shared.job.store(address, Ordering::Release);
        let fork = (shared.claims.load(Ordering::Relaxed) >> 32).wrapping_add(1) & 0xFFFF_FFFF;
        shared.claims.store(claims_word(fork, count, 0), Ordering::Release);
        for w in &self.workers {
            w.thread().unpark();
        }
        while let Some(k) = claim(&shared.claims) {
            job.run(k);
        }
        while job.done.load(Ordering::Acquire) < count {
            std::hint::spin_loop();
        }
        shared.busy.store(false, Ordering::Release);
        if job.panicked.load(Ordering::Relaxed) {
            panic!("an item of a fork–join panicked");
        }
    }
}

impl Drop for ForkJoin {
    fn drop(&mut self) {
        if let Some(shared) = &self.shared {
            shared.stop.store(true, Ordering::SeqCst);
            for w in &self.workers {
                w.thread().unpark();
            }
        }
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// A slice the items of one fork–join write at disjoint ranges: each block's item its own
/// block's pins of a channel that the whole array shares.
pub struct SharedRows<'a, T> {
    ptr: *mut T,
    len: usize,
    _borrow: PhantomData<&'a mut [T]>,
}

// SAFETY: the elements are reached only through `range_mut`, whose callers promise disjoint
// ranges; moving `T`s between threads needs `T: Send`.
unsafe impl<T: Send> Send for SharedRows<'_, T> {}
unsafe impl<T: Send> Sync for SharedRows<'_, T> {}

impl<'a, T> SharedRows<'a, T> {
    /// Share `slice` (borrowed mutably for as long as this lives).
    pub fn new(slice: &'a mut [T]) -> Self {
        Self {
            ptr: slice.as_mut_ptr(),
            len: slice.len(),
            _borrow: PhantomData,
        }
    }

    /// The elements `range`, to write.
    ///
    /// # Safety
    ///
    /// No other reference to any of these elements may be alive while the returned one is: in
    /// a fork–join, each item takes only its own block's range.
    ///
    /// # Panics
    ///
    /// If `range` is not inside the slice.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn range_mut(&self, range: Range<usize>) -> &mut [T] {
        assert!(
            range.start <= range.end && range.end <= self.len,
            "rows outside the slice"
        );
        // SAFETY: inside the slice (checked), unaliased (the caller's promise).
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(range.start), range.len()) }
    }
}

/// A raw pointer the items' closure may carry between threads (see [`ForkJoin::for_each_mut`]).
struct SendPtr<T>(*mut T);
// SAFETY: the pointer is only dereferenced at indices claimed by one thread (T: Send).
unsafe impl<T: Send> Sync for SendPtr<T> {}
unsafe impl<T: Send> Send for SendPtr<T> {}

/// A worker's life: claim items of the fork under way while there are any; else spin for
/// [`WORKER_SPIN`], then park until the next fork unparks it.
fn work(shared: &Shared) {
    let mut idle_since: Option<Instant> = None;
    let mut spins: u32 = 0;
    loop {
        if shared.stop.load(Ordering::Acquire) {
            return;
        }
        if let Some(k) = claim(&shared.claims) {
            // SAFETY: item `k` of the latest fork is ours: that fork's caller published its job
            // before the claims (acquired by the claim) and keeps it alive until `k` is done.
            let job = unsafe { &*shared.job.load(Ordering::Acquire) };
            job.run(k);
            (idle_since, spins) = (None, 0);
            continue;
        }
        spins = spins.wrapping_add(1);
        if spins % 64 != 0 {
            std::hint::spin_loop();
            continue;
        }
        let since = *idle_since.get_or_insert_with(Instant::now);
        if since.elapsed() >= WORKER_SPIN {
            // An unpark after the claim above makes this return at once.
            thread::park();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_cover_the_array_in_order_and_small_arrays_are_one_block() {
        assert_eq!(row_blocks(5, 5), vec![0..25]);
        for (rows, cols) in [(100, 100), (64, 64), (11, 300), (3, 1000)] {
            let blocks = row_blocks(rows, cols);
            assert_eq!(blocks.len(), BLOCKS.min(rows));
            assert_eq!(blocks.first().unwrap().start, 0);
            assert_eq!(blocks.last().unwrap().end, rows * cols);
            for pair in blocks.windows(2) {
                assert_eq!(pair[0].end, pair[1].start);
                assert_eq!(pair[0].len() % cols, 0, "whole rows");
            }
        }
    }

    #[test]
    fn blocks_write_their_own_rows_of_a_shared_slice() {
        let pool = ForkJoin::new(2);
        let mut blocks = row_blocks(64, 64);
        let mut values = vec![0usize; 64 * 64];
        let shared = SharedRows::new(&mut values);
        pool.for_each_mut(&mut blocks, |pins| {
            // SAFETY: the blocks' ranges are disjoint.
            for (i, v) in unsafe { shared.range_mut(pins.clone()) }.iter_mut().enumerate() {
                *v = pins.start + i;
            }
        });
        assert!(values.iter().enumerate().all(|(i, &v)| v == i));
    }

    #[test]
    fn a_fork_inside_an_item_or_from_a_second_thread_runs_on_its_caller() {
        let pool = ForkJoin::new(2);
        let mut outer: Vec<Vec<u32>> = vec![vec![0; 5]; 6];
        pool.for_each_mut(&mut outer, |inner| pool.for_each_mut(inner, |v| *v += 1));
        assert!(outer.iter().flatten().all(|&v| v == 1));
        let mut a = vec![0u32; 40];
        let mut b = vec![0u32; 40];
        std::thread::scope(|scope| {
            scope.spawn(|| {
                for _ in 0..300 {
                    pool.for_each_mut(&mut a, |v| *v += 1);
                }
            });
            for _ in 0..300 {
                pool.for_each_mut(&mut b, |v| *v += 1);
            }
        });
        assert!(a.iter().chain(&b).all(|&v| v == 300));
    }

    #[test]
    fn every_item_is_done_once_on_any_thread_count_and_a_panic_reaches_the_caller() {
        for threads in [1, 2, 3, 8] {
            let pool = ForkJoin::new(threads);
            let mut items: Vec<(usize, u32)> = (0..37).map(|k| (k, 0)).collect();
            for _ in 0..500 {
                pool.for_each_mut(&mut items, |(k, count)| {
                    *count += 1;
                    *k = k.wrapping_mul(3);
                });
            }
            assert!(items.iter().all(|&(_, c)| c == 500), "{threads} threads");
            let mut poisoned = vec![false; 9];
            poisoned[4] = true;
            let panicked = catch_unwind(AssertUnwindSafe(|| pool.for_each_mut(&mut poisoned, |p| assert!(!*p))));
            assert!(panicked.is_err(), "{threads} threads: the panic is lost");
            // The pool still works after a panic.
            pool.for_each_mut(&mut items, |(_, c)| *c = 0);
            assert!(items.iter().all(|&(_, c)| c == 0));
        }
    }
}
