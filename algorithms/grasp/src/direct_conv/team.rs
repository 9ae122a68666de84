//! The threads one inference splits its direct convolutions over: the calling thread and
//! `threads - 1` helpers.
//!
//! Each convolution is cut into independent tasks (output rows, or panels of pixels) that
//! every thread claims from one atomic counter until none is left; the caller then waits for
//! the tasks the helpers hold. Each output value is computed by the same code whichever thread
//! takes it, so the maps are bit for bit those of one thread.
//!
//! Why not rayon, which tract's own `Executor` uses: a rayon pool runs the work on its own
//! threads while the caller, the inference stage's thread, blocks; here the caller takes tasks
//! too, so `threads = 2` means one helper, and a helper that has not woken up yet costs
//! nothing: the caller then takes every task itself. Nothing is allocated per job.
//!
//! Between jobs a helper spins for at most `spin_us` (the gaps between one inference's
//! convolutions are tens of microseconds), then parks; [`Team::wake`] unparks the helpers
//! ahead of an inference, so that their wake-up overlaps the input copy, and [`Team::rest`]
//! parks them at its end: between frames a helper takes no CPU from the other stages (on a
//! two-core computer the stages before inference need the core it would spin on). How the job
//! is handed over:
//! 1. The caller writes the job and its task count, then bumps `epoch`.
//! 2. A helper that sees a new epoch registers in `active`, and only then checks that this
//!    epoch's job is still open (`closed` is not it); it claims tasks from `next`.
//! 3. The caller, once `done` counts every task, closes the epoch and waits until `active` is
//!    0: a helper registered before the close is waited for, one registering after it sees the
//!    close and never reads the job. So the job (a borrow of the caller's stack) outlives every
//!    read of it.

use std::cell::{Cell, UnsafeCell};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::SeqCst};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// One job: task `t` of `tasks`.
type Job = dyn Fn(usize) + Sync;

/// A pointer to the caller's job, valid while its epoch is open.
#[derive(Clone, Copy)]
struct JobRef(*const Job);

/// State shared by the caller and the helpers.
struct Shared {
    /// The open job (written by the caller before it bumps `epoch`).
    job: UnsafeCell<JobRef>,
    /// Tasks of the open job.
    tasks: AtomicUsize,
    /// The next task to claim.
    next: AtomicUsize,
    /// Tasks finished.
    done: AtomicUsize,
    /// The current job's number.
    epoch: AtomicUsize,
    /// The last job the caller closed.
    closed: AtomicUsize,
    /// Helpers inside a job.
    active: AtomicUsize,
    /// A task panicked (the caller re-raises it).
    panicked: AtomicBool,
    /// A caller holds the team (a second concurrent caller runs its job alone).
    busy: AtomicBool,
    /// Per helper: parked or about to park.
    sleeping: Vec<AtomicBool>,
    /// The team is being dropped.
    shutdown: AtomicBool,
    /// Between inferences: helpers park as soon as a job ends instead of spinning.
    resting: AtomicBool,
    /// How long a helper spins for the next job before it parks.
    spin: Duration,
}

// SAFETY: `job` is written only by the caller that holds `busy`, while no helper is inside a
// job (`active` is 0 after the previous close), and read by helpers only inside an open job
// (module docs, steps 1-3); every other field is atomic.
unsafe impl Sync for Shared {}
// SAFETY: as above; the job pointer is only dereferenced under that protocol.
unsafe impl Send for Shared {}

/// The caller's thread and its helpers (module docs).
pub struct Team {
    shared: Arc<Shared>,
    helpers: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for Team {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Team")
            .field("threads", &self.threads())
            .field("spin", &self.shared.spin)
            .finish()
    }
}

impl Team {
    /// A team of `threads` (the caller and `threads - 1` helpers, named `{name}-1`...) whose
    /// helpers spin `spin_us` for the next job before parking. `threads` <= 1 gives a team
    /// that runs every job on the caller.
    pub fn new(threads: usize, spin_us: u64, name: &str) -> std::io::Result<Self> {
        let helpers = threads.saturating_sub(1);
        let shared = Arc::new(Shared {
            job: UnsafeCell::new(JobRef(std::ptr::null::<fn(usize)>() as *const Job)),
            tasks: AtomicUsize::new(0),
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            epoch: AtomicUsize::new(0),
            closed: AtomicUsize::new(0),
            active: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            busy: AtomicBool::new(false),
            sleeping: (0..helpers).map(|_| AtomicBool::new(false)).collect(),
            shutdown: AtomicBool::new(false),
            resting: AtomicBool::new(false),
            spin: Duration::from_micros(spin_us),
        });
        let mut team = Self {
            shared,
            helpers: Vec::with_capacity(helpers),
        };
        for index in 0..helpers {
            let shared = Arc::clone(&team.shared);
            let handle = std::thread::Builder::new()
                .name(format!("{name}-{}", index + 1))
                .spawn(move || helper(&shared, index))?;
            team.helpers.push(handle);
        }
        Ok(team)
    }

    /// Threads a job runs on, the caller's included.
    pub fn threads(&self) -> usize {
        self.helpers.len() + 1
    }

    /// Unpark the parked helpers, so that they spin for the next job (call ahead of an
    /// inference).
    pub fn wake(&self) {
        self.shared.resting.store(false, SeqCst);
        for (flag, handle) in self.shared.sleeping.iter().zip(&self.helpers) {
            if flag.load(SeqCst) {
                handle.thread().unpark();
            }
        }
    }

    /// Let the helpers park now rather than spin out `spin_us` (call at the end of an
    /// inference); the next [`Team::wake`] or job wakes them.
    pub fn rest(&self) {
        self.shared.resting.store(true, SeqCst);
    }

    /// Run `job(t)` for every `t < tasks`, on this thread and the helpers; returns when every
    /// task is done. A task that panics (on any thread; the panic hook prints it there) is
    /// counted as done, and this panics once the job is closed, so nothing waits for it.
    pub fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        let s = &*self.shared;
        if self.helpers.is_empty() || tasks <= 1 || s.busy.swap(true, SeqCst) {
            (0..tasks).for_each(job);
            return;
        }
        // SAFETY: lifetime erasure only; the job is read by helpers only while its epoch is
        // open, and this function closes it and waits for `active` = 0 before returning.
        let erased: *const Job =
            unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync + '_), &'static Job>(job) };
        // SAFETY: `busy` is ours and no helper is inside a job (the previous run waited for
        // `active` = 0), so nobody reads `job` now.
        unsafe { *s.job.get() = JobRef(erased) };
        s.tasks.store(tasks, SeqCst);
        s.next.store(0, SeqCst);
        s.done.store(0, SeqCst);
        let epoch = s.epoch.fetch_add(1, SeqCst) + 1;
        self.wake();
        claim_tasks(s, job);
        wait_until(|| s.done.load(SeqCst) >= tasks);
        s.closed.store(epoch, SeqCst);
        wait_until(|| s.active.load(SeqCst) == 0);
        let panicked = s.panicked.swap(false, SeqCst);
        s.busy.store(false, SeqCst);
        assert!(!panicked, "a direct-convolution task panicked");
    }
}

impl Drop for Team {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, SeqCst);
        for handle in self.helpers.drain(..) {
            handle.thread().unpark();
            let _ = handle.join();
        }
    }
}

/// Claim and run tasks of the open job until none is left.
fn claim_tasks(s: &Shared, job: &(dyn Fn(usize) + Sync)) {
    let tasks = s.tasks.load(SeqCst);
    loop {
        let t = s.next.fetch_add(1, SeqCst);
        if t >= tasks {
            return;
        }
        // Counted even when it panics, so that nobody waits for it.
        let result = catch_unwind(AssertUnwindSafe(|| job(t)));
        s.done.fetch_add(1, SeqCst);
        if result.is_err() {
            s.panicked.store(true, SeqCst);
        }
    }
}

/// Spin until `ready`, yielding the CPU now and then (a helper waited for may need it).
fn wait_until(ready: impl Fn() -> bool) {
    let mut spins = 0u32;
    while !ready() {
        spins = spins.wrapping_add(1);
        if spins.is_multiple_of(1024) {
            std::thread::yield_now();
        } else {
            std::hint::spin_loop();
        }
    }
}

/// A helper's life: wait for a job (spin, then park), take part in it, repeat.
fn helper(s: &Shared, index: usize) {
    let mut seen = s.epoch.load(SeqCst);
    loop {
        let mut spin_start = Instant::now();
        let mut spins = 0u32;
        loop {
            if s.shutdown.load(SeqCst) {
                return;
            }
            let epoch = s.epoch.load(SeqCst);
            if epoch != seen {
                seen = epoch;
                break;
            }
            spins = spins.wrapping_add(1);
            if !spins.is_multiple_of(64) {
                std::hint::spin_loop();
                continue;
            }
            if !s.resting.load(SeqCst) && spin_start.elapsed() < s.spin {
                continue;
            }
            // Park: announce it, then look once more, so that a job published meanwhile
            // (whose caller saw no sleeper) is not missed.
            s.sleeping[index].store(true, SeqCst);
            if s.epoch.load(SeqCst) == seen && !s.shutdown.load(SeqCst) {
                std::thread::park();
            }
            s.sleeping[index].store(false, SeqCst);
            spin_start = Instant::now();
        }
        s.active.fetch_add(1, SeqCst);
        if s.epoch.load(SeqCst) == seen && s.closed.load(SeqCst) != seen {
            // SAFETY: this epoch is open and we are registered in `active`, so the caller
            // waits for us before its job goes out of scope (module docs, step 3).
            let job = unsafe { &*(*s.job.get()).0 };
            claim_tasks(s, job);
        }
        s.active.fetch_sub(1, SeqCst);
    }
}

thread_local! {
    /// The team the direct kernels on this thread split their work over ([`with_team`]).
    static CURRENT: Cell<*const Team> = const { Cell::new(std::ptr::null()) };
}

/// Run `f` with `team` as this thread's team for the direct kernels (none: they run on this
/// thread alone), the way tract scopes its executor.
pub fn with_team<R>(team: Option<&Team>, f: impl FnOnce() -> R) -> R {
    struct Restore(*const Team);
    impl Drop for Restore {
        fn drop(&mut self) {
            CURRENT.with(|c| c.set(self.0));
        }
    }
    let ptr = team.map_or(std::ptr::null(), |t| t as *const Team);
    let _restore = Restore(CURRENT.with(|c| c.replace(ptr)));
    f()
}

/// Run `job(t)` for every `t < tasks` on this thread's team ([`with_team`]), or here alone.
pub fn parallel_for(tasks: usize, job: &(dyn Fn(usize) + Sync)) {
    let team = CURRENT.with(|c| c.get());
    if team.is_null() {
        (0..tasks).for_each(job);
    } else {
        // SAFETY: `with_team` keeps the team borrowed for as long as it is current.
        unsafe { &*team }.run(tasks, job);
    }
}

/// A raw output pointer tasks write disjoint parts of.
#[derive(Clone, Copy)]
pub(crate) struct SharedOut(*mut f32);

impl SharedOut {
    /// The buffer's start (a method, so that closures capture the whole `Sync` wrapper rather
    /// than the raw pointer field).
    pub(crate) fn ptr(self) -> *mut f32 {
        self.0
    }

    /// Share `buffer`'s start with tasks.
    pub(crate) fn new(buffer: &mut [f32]) -> Self {
        Self(buffer.as_mut_ptr())
    }
}
// SAFETY: each task writes only its own part of the buffer (the kernels' task split), and
// the caller reads it only after `Team::run` returned.
unsafe impl Sync for SharedOut {}
// SAFETY: as above.
unsafe impl Send for SharedOut {}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU64;

    #[test]
    fn every_task_runs_once_whoever_takes_it() {
        let team = Team::new(3, 50, "test-team").unwrap();
        for tasks in [0, 1, 2, 7, 100, 1000] {
            let counts: Vec<AtomicU64> = (0..tasks).map(|_| AtomicU64::new(0)).collect();
            team.run(tasks, &|t| {
                counts[t].fetch_add(1, SeqCst);
            });
            assert!(counts.iter().all(|c| c.load(SeqCst) == 1), "{tasks} tasks");
        }
    }

    #[test]
    fn jobs_that_must_wake_parked_helpers_run_every_task_once() {
        // spin 0: the helpers park after every job, so every job races their wake-up.
        let team = Team::new(2, 0, "test-park").unwrap();
        for round in 0..300 {
            let counts: Vec<AtomicU64> = (0..64).map(|_| AtomicU64::new(0)).collect();
            team.run(64, &|t| {
                counts[t].fetch_add(1, SeqCst);
                std::hint::black_box((0..500u64).sum::<u64>());
            });
            assert!(counts.iter().all(|c| c.load(SeqCst) == 1), "round {round}");
        }
    }

    #[test]
    fn a_second_caller_at_the_same_time_runs_its_job_alone_and_correctly() {
        let team = Arc::new(Team::new(2, 100, "test-busy").unwrap());
        let callers: Vec<_> = (0..3)
            .map(|_| {
                let team = Arc::clone(&team);
                std::thread::spawn(move || {
                    for _ in 0..200 {
                        let counts: Vec<AtomicU64> = (0..40).map(|_| AtomicU64::new(0)).collect();
                        team.run(40, &|t| {
                            counts[t].fetch_add(1, SeqCst);
                        });
                        assert!(counts.iter().all(|c| c.load(SeqCst) == 1));
                    }
                })
            })
            .collect();
        for caller in callers {
            caller.join().unwrap();
        }
    }

    #[test]
    fn a_panicking_task_is_raised_on_the_caller_and_the_team_goes_on() {
        let team = Team::new(2, 50, "test-panic").unwrap();
        // Task 17 panics on whichever thread claims it; the job still ends and panics here.
        let result = catch_unwind(AssertUnwindSafe(|| {
            team.run(32, &|t| assert!(t != 17, "task 17"));
        }));
        assert!(result.is_err());
        let ran = AtomicU64::new(0);
        team.run(32, &|_| {
            ran.fetch_add(1, SeqCst);
        });
        assert_eq!(ran.load(SeqCst), 32);
    }

    #[test]
    fn without_a_team_the_job_runs_here() {
        let me = std::thread::current().id();
        let elsewhere = AtomicU64::new(0);
        parallel_for(10, &|_| {
            if std::thread::current().id() != me {
                elsewhere.fetch_add(1, SeqCst);
            }
        });
        assert_eq!(elsewhere.load(SeqCst), 0);
    }
}
